"""Model verbs: train, evaluate, predict, demo. Model names and their flags come from the registry."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ..errors import ConfigError
from ..evaluation.adaptive import METHODS, MIN_POINTS, WINDOW
from ..models import registry
from ..training.train import PRESET_MODEL_OPTIONS, PRESETS, SELECT_METRICS, SMOOTH_MODES


def train_config(a):
    cfg = replace(PRESETS[a.preset])
    for k in ("epochs", "batch_size", "lr", "seed", "patience", "weight_decay", "mirror", "speed_scale", "truncate",
              "init_from", "select", "cosine", "ema", "beta_nll", "main_repeat", "drop_neighbours",
              "smooth", "smooth_mode"):
        v = getattr(a, k)
        if v is not None:
            setattr(cfg, k, v)
    if a.extra_data:
        cfg.extra_data = tuple(a.extra_data)
    if a.keep_shared_ids == []:  # the flag alone: every extra dataset
        cfg.exclude_shared_ids = False
    elif a.keep_shared_ids:
        cfg.keep_shared_ids_of = tuple(a.keep_shared_ids)
    if a.extra_val:
        cfg.extra_val = True

    return cfg


def model_config(a):
    """The model config of ``gstcn train``: the preset's model options (``PRESET_MODEL_OPTIONS``), then the
    flags given (a flag wins over the preset)."""
    for k, v in PRESET_MODEL_OPTIONS.get(a.preset, {}).get(a.model, {}).items():
        if getattr(a, f"model_{k}", None) is None:
            setattr(a, f"model_{k}", v)
    return registry.config_from_flags(a.model, a)


def recipe_warning(preset: str, extra_data) -> str | None:
    """The stderr note of ``gstcn train --preset recipe`` without ``--extra-data``: the recipe was chosen with
    the per-vehicle NGSIM rows added, and on the 360 US-101 training scenes alone it is no better than
    constant velocity (README, Training)."""
    if preset != "recipe" or extra_data:
        return None
    return ("--preset recipe is meant with --extra-data (e.g. the per-vehicle NGSIM rows of "
            "../shared/data/ngsim-us101-partial, `gstcn prepare` them first): trained on the 360 US-101 scenes "
            "alone it was measured level with constant velocity on their test split (README, Training)")


def cmd_train(a) -> int:
    from ..models.gstcn import count_parameters
    from ..training.train import train

    note = recipe_warning(a.preset, a.extra_data)
    if note and not a.resume:
        print(f"note: {note}", file=sys.stderr)
    mcfg = model_config(a)
    saved = Path(a.run) / "config.json"
    if a.resume and saved.exists():  # the run goes on with its own model, not the one today's options make
        try:
            run = json.loads(saved.read_text())
            print(f"{registry.display(run.get('arch', 'gstcn'))} parameters: {run['parameters']:,} (the run's)",
                  file=sys.stderr)
        except (OSError, ValueError, KeyError, TypeError):
            pass  # train() names an unreadable config
    else:
        n = count_parameters(registry.build_model(a.model, mcfg))
        print(f"{registry.display(a.model)} parameters: {n:,}" + (" (the paper reports 48.9K; README explains)"
                                                                  if a.model == "gstcn" else ""), file=sys.stderr)
    best = train(a.data, a.run, mcfg, train_config(a), resume=a.resume, devices=a.devices,
                 accelerator=a.accelerator, strategy=a.strategy, num_nodes=a.num_nodes, max_time=a.max_time,
                 arch=a.model, epochs=a.epochs if a.resume else None)
    print(f"best checkpoint: {best}")
    return 0


def report_predictors(checkpoints, spec, no_cv: bool, ensemble: bool = False) -> dict:
    """What `gstcn evaluate` (and `gstcn bench evaluate`) score: the checkpoints (as one ensemble with
    ``ensemble``) and, unless ``no_cv``, every untrained registry model (the CVs)."""
    untrained = () if no_cv else tuple(registry.names(trained=False))
    return predictors(checkpoints, spec, untrained, ensemble)


def checkpoint_name(c) -> str:
    """A checkpoint's name in a report: its run folder's (``<run>/checkpoints/X.ckpt``), else its folder's and
    file's (``<run>/calibrated.ckpt``: "<run>, calibrated"; a file in the current folder: its own)."""
    p = Path(c)
    if p.parent.name == "checkpoints":
        return p.parent.parent.name
    return f"{p.parent.name}, {p.stem}" if p.parent.name else p.stem


def predictors(checkpoints, spec, untrained=("cv",), ensemble: bool = False) -> dict:
    """{table label: predictor}: the trained checkpoints (with ``ensemble``: one predictor, their moment-
    matched mixture), then the untrained registry models (CV) built for the data's scene spec."""
    from ..models.checkpoint import load_model

    preds = {}
    if ensemble:
        m = load_ensemble(checkpoints)
        preds[f"{registry.label(m.arch)} (ensemble of {len(checkpoints)})"] = m
        checkpoints = []
    names = [checkpoint_name(c) for c in checkpoints]
    for c, name in zip(checkpoints, names):
        if names.count(name) > 1:  # two checkpoints of one run (best and last): the file tells them apart
            name = f"{name}, {Path(c).stem}"
        m = load_model(c)
        label = registry.display(getattr(m, "arch", "gstcn"))
        label = f"{label} ({name})" if len(checkpoints) > 1 else label
        if label in preds:
            raise ConfigError(f"--checkpoint {c} is given twice (or two files share its run and name): each "
                              "checkpoint once")
        preds[label] = m
    for arch in untrained:
        preds[registry.display(arch)] = registry.build_model(arch, spec=spec)
    return preds


def load_ensemble(checkpoints):
    from ..models.checkpoint import load_model
    from ..models.ensemble import Ensemble

    return Ensemble([load_model(c) for c in checkpoints]).eval()


def scoring_checks(ds, a):
    """``--split all`` scores every scene of a file the models never saw: refused where a checkpoint's run
    trained on ``--data`` (its training scenes would be scored), and every vehicle of a vehicle-split file is
    ground truth then (not only those of the scene's own split). A file prepared with ``--centre-future`` is
    scored with a warning: its centres leave the section early, so each horizon averages other vehicles."""
    import numpy as np

    from ..evaluation.crossfit import trained_on_windows
    from ..models.checkpoint import run_config

    if a.split == "all":
        cache: dict = {}
        for c in a.checkpoint:
            if run_config(c) is None:  # a checkpoint copied on its own: nothing says what it trained on
                print(f"warning: --split all: {c} has no run config.json beside it, so its training scenes "
                      f"cannot be checked against {a.data}", file=sys.stderr)
                continue
            # every file its run (or its pre-training) trained on, window by window: not only --data by path,
            # and refused where such a file is not there to check against
            seen = trained_on_windows(c, ds, np.arange(len(ds)), cache)
            if seen is not None:
                raise ConfigError(f"--split all: {c} was trained on {seen[1]} of the windows of {a.data} (through "
                                  f"{seen[0]}); it would be scored on its own training scenes (use --split test, or "
                                  "--split train to score them knowingly)")
        print(f"--split all: every scene of {a.data}, those of its train and val splits too; a fair score only "
              "where the models never trained on this file (no checkpoint's run config names it)", file=sys.stderr)
        ds.trk_split = None
    if ds.config.centre_future_seconds is not None:
        print(f"warning: {a.data} was prepared with --centre-future {ds.config.centre_future_seconds:g} (a centre "
              "need not be observed to the end of the future): each horizon's RMSE averages the vehicles still in "
              "view then, so the horizons are not comparable with each other or with other files", file=sys.stderr)
    return ds


def cross_fitted_predictors(a, ds) -> dict:
    """``--cross-fitted``: the checkpoints as one predictor, each window of ``ds`` from the checkpoint whose
    training file held it out as test (``ds``'s split becomes those windows), and the CVs on the same windows."""
    from ..evaluation.crossfit import cross_fitted

    if a.ensemble or a.split != "test":
        raise ConfigError("--cross-fitted scores the folds' test windows, each by its own fold's model: not with "
                          "--ensemble or another --split")
    model, _ = cross_fitted(a.checkpoint, ds, a.data)
    untrained = () if a.no_cv else tuple(registry.names(trained=False))
    return {model.name: model} | {registry.display(u): registry.build_model(u, spec=ds.spec) for u in untrained}


def evaluate_checks(a) -> None:
    """Options of ``gstcn evaluate`` refused before any data is read: values out of range, settings given
    without the option they set (they would be ignored), and an --out that cannot be written (found only after
    the whole evaluation otherwise)."""
    import math
    import os

    from ..evaluation.evaluate import report_stem

    if a.samples < 0:
        raise ConfigError(f"--samples {a.samples}: K for best-of-K, at least 0 (0: means only)")
    if a.bootstrap == 1:
        raise ConfigError("--bootstrap 1: one resample gives no interval; 0 (off) or a number of resamples "
                          "(1000, e.g.)")
    if a.bootstrap_block is not None:
        if not math.isfinite(a.bootstrap_block):
            raise ConfigError(f"--bootstrap-block {a.bootstrap_block}: a positive number of seconds")
        if not a.bootstrap:
            raise ConfigError("--bootstrap-block sets the blocks of --bootstrap R: give --bootstrap too")
    check_adapt_flags(a)
    if a.out:
        folder = report_stem(a.out).parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {a.out}: cannot make its folder {folder} ({exc.strerror})") from None
        if not os.access(folder, os.W_OK):
            raise ConfigError(f"--out {a.out}: its folder {folder} is not writable")


def check_adapt_flags(a) -> None:
    """The --adapt-* settings only apply with --adapt-spread: given without it they are refused, not ignored."""
    from ..evaluation.adaptive import MIN_POINTS, WINDOW

    if a.adapt_refit_every < 0:
        raise ConfigError(f"--adapt-refit-every {a.adapt_refit_every}: a count of errors, at least 0")
    given = [f for f, v, d in (("--adapt-window", a.adapt_window, WINDOW), ("--adapt-min", a.adapt_min, MIN_POINTS),
                               ("--adapt-method", a.adapt_method, "quantiles"),
                               ("--adapt-refit-every", a.adapt_refit_every, 0)) if v != d]
    if given and not a.adapt_spread:
        raise ConfigError(f"{', '.join(given)}: settings of --adapt-spread; give --adapt-spread too")


def cmd_evaluate(a) -> int:
    from ..data.scenes import SceneDataset
    from ..evaluation.evaluate import (
        evaluate_all,
        fewest_blocks,
        format_axis_calibration,
        format_calibration,
        format_intervals,
        format_table,
        write_report,
    )
    from ..evaluation.intervals import FEW_BLOCKS, Bootstrap

    evaluate_checks(a)
    ds = scoring_checks(SceneDataset.load(a.data), a)
    transform = None
    if a.entering:
        from ..experiments.corruption import Entering

        transform = Entering(a.entering, a.seed)
    adapt = adapt_settings(a)
    split_meta = ds.meta.get("split", {}) if isinstance(ds.meta.get("split"), dict) else {}
    file_block = split_meta.get("block_seconds") if split_meta.get("method") == "time" else None
    block = a.bootstrap_block if a.bootstrap_block is not None else (file_block or 60.0)
    try:  # (its own errors before the warning about its length)
        boot = Bootstrap(a.bootstrap, block, a.seed)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if a.bootstrap and file_block and block < file_block:
        print(f"warning: --bootstrap-block {block:g} s is shorter than the {file_block:g} s blocks {a.data}'s time "
              "split was cut in: neighbouring blocks share traffic, so the intervals come out too narrow",
              file=sys.stderr)
    if a.cross_fitted:
        preds = cross_fitted_predictors(a, ds)
    else:
        preds = report_predictors(a.checkpoint, ds.spec, a.no_cv, a.ensemble)
    rep = evaluate_all(preds, ds, a.split, a.samples, a.seed,
                       a.by_site, sampler=a.sampler, by_maneuver=a.by_maneuver, by_history=a.by_history,
                       transform=transform, by_speed=a.by_speed, adapt=adapt, by_past_cv=a.by_past_cv,
                       bootstrap=boot)
    rep["data"] = str(a.data)
    if a.cross_fitted:
        rep["cross_fitted"] = {"checkpoints": [str(c) for c in a.checkpoint]}
    if a.entering:
        rep["entering"] = a.entering
    from ..gaussian import SAMPLERS

    how = SAMPLERS[a.sampler]
    best = (f"best-of-{a.samples}: per vehicle the sampled trajectory with the lowest ADE ({a.sampler} samples: "
            f"{how})" if a.samples else "means only (--samples 0: no best-of-K)")
    print(f"RMSE in metres on {rep['scenes']} {a.split} scenes of {a.data}; {best}")
    print(format_table(rep))
    if adapt:
        print(f"\nSpread adapted causally (--adapt-spread: the scenes in time order, per step the latest "
              f"{adapt.window} errors already resolved; the model's own until every step has {adapt.min_points}):")
        for name, r in rep["results"].items():
            log = r["mean"]["adapt_spread"]
            print(f"  {name}: {log['scenes_adapted']} of {log['scenes']} scenes with the adapted spread" +
                  ("; at the end scale x" + " / ".join(f"{log['scale'][s - 1]:.2f}" for s in ds.spec.horizon_steps)
                   + ", dof " + " / ".join(f"{log['dof'][s - 1]:.2f}" for s in ds.spec.horizon_steps)
                   + " at the horizons" if "scale" in log else ""))
    cal = format_calibration(rep)
    if cal:
        by = [w for w, on in (("maneuver", a.by_maneuver), ("history", a.by_history), ("speed", a.by_speed),
                              ("past CV error", a.by_past_cv)) if on]
        who = "all vehicles" + (", then by " + " and by ".join(by) if by else "")
        print(f"\nCalibration: true positions ({who}) inside the predicted ellipse of each nominal "
              "probability (below nominal: overconfident)")
        print(cal)
        print("\nPer axis of the error whitened by the predicted covariance (along the lanes; across them, given "
              "the error along): inside that axis's own interval")
        print(format_axis_calibration(rep))
    iv = format_intervals(rep)
    if iv:
        print(f"\n{boot.level:.0%} intervals (means; best of K: RMSE): {boot.resamples} resamples of the scored "
              f"scenes' {boot.block_seconds:g} s blocks of time (the unit the leak-free split draws), every model "
              "with the same draws")
        print(iv)
        few = fewest_blocks(rep)
        if few is not None and few < FEW_BLOCKS:
            print(f"warning: only {few} block(s) of time in the scored scenes: a bootstrap of so few cannot say how "
                  "much the numbers would move on other traffic (its intervals are then far too narrow); the split "
                  "holds that few independent stretches of traffic", file=sys.stderr)
    if a.out:
        print("wrote " + ", ".join(map(str, write_report(rep, a.out))))
    return 0


def cmd_calibrate(a) -> int:
    import numpy as np

    from ..training.calibrate import TILT_SECONDS, calibrate_checkpoint, calibrate_on_held_out, largest_miss

    if (a.data is None) == (a.held_out is None):
        raise ConfigError("calibrate: give --data (fit on its --split with the checkpoint's own predictions) or "
                          "--held-out RUN.ckpt:DATA.npz ... (fit on other runs' held-out windows), one of the two")
    dof = lambda key: " / ".join(f"{v:.2f}" for v in rec[key])
    pct = lambda cov: "; ".join(f"{int(p * 100)}% " + " / ".join(f"{100 * c:.1f}" for c in row)
                                for p, row in zip(rec["levels"], cov))
    if a.held_out is not None and (a.folds or a.split is not None):
        raise ConfigError("calibrate: --split and --folds choose and cross-fit the --data fit's scenes; --held-out "
                          "fits on each pair's test split, held out already")
    if a.held_out is None and a.not_on:
        raise ConfigError("calibrate: --not-on leaves windows out of a --held-out fit; give --held-out")
    if a.held_out is None and a.jitter_tilt is not None:
        raise ConfigError("calibrate: --jitter-tilt is fitted with a --held-out fit; give --held-out")
    if a.jitter_tilt is None:
        a.jitter_tilt = TILT_SECONDS
    if a.held_out is not None:
        pairs = []
        for item in a.held_out:
            run, sep, data = item.rpartition(":")
            if not sep or not run or not data:
                raise ConfigError(f"--held-out {item}: give RUN.ckpt:DATA.npz (a run's checkpoint, a colon, the "
                                  "prepared file whose test split the run did not train on)")
            pairs.append((run, data))
        rec = calibrate_on_held_out(a.checkpoint, pairs, a.out, a.not_on, a.jitter_tilt)
        at = [s - 1 for s in rec["horizon_steps"]]  # printed at the report's horizons (the record has every step)
        dof = lambda key: " / ".join(f"{rec[key][i]:.2f}" for i in at)
        pct = lambda cov: "; ".join(f"{int(p * 100)}% " + " / ".join(f"{100 * row[i]:.1f}" for i in at)
                                    for p, row in zip(rec["levels"], cov))
        print(f"degrees of freedom per step refitted on {rec['vehicles']:,} held-out vehicles of {len(pairs)} "
              f"run(s) (means and covariances of {a.checkpoint} unchanged); at "
              f"{' / '.join(f'{h:g}' for h in rec['horizons_s'])} s:")
        if "not_on" in rec:
            print(f"  left out: the windows of {', '.join(rec['not_on']['recordings_left_out'])} (the test "
                  f"traffic of {a.not_on})")
        for r in rec["held_out"]:
            print(f"  {r['checkpoint']} on the {r['scenes']} test scenes of {r['data']}: ellipses hold "
                  f"{pct(r['coverage_own'])}% with its own dof, {pct(r['coverage_after'])}% with the fitted ones")
        print(f"  dof before: {dof('dof_before')}\n  dof after:  {dof('dof_after')}")
        tilt = rec.get("jitter_tilt")
        if tilt:
            slopes = " / ".join(f"{v:+.3f}" for v in tilt["slope"][:tilt["steps"]])
            print(f"  jitter tilt at the steps up to {tilt['seconds']:g} s: sigma x (j / "
                  f"{1000 * tilt['j_ref_m']:.1f} mm)^slope, slope {slopes}; pooled, the dof "
                  f"alone: ellipses hold {pct(tilt['coverage_dof_alone'])}%, the tilt lowers the NLL by "
                  f"{tilt['nll_gain_over_dof_alone']:.4f}")
        print(f"  pooled: ellipses hold {pct(rec['coverage_own'])}% with the runs' own dof, "
              f"{pct(rec['coverage_after'])}% fitted; NLL {rec['nll_gain_over_own']:.4f} lower")
        print(f"wrote {a.out}")
        return 0
    split = a.split or "val"
    rec = calibrate_checkpoint(a.checkpoint, a.data, a.out, split, a.folds)
    print(f"degrees of freedom per step refitted on {rec['vehicles']:,} vehicles of {rec['scenes']} {split} scenes "
          f"of {a.data} (means and covariances unchanged)")
    print(f"  dof before: {dof('dof_before')}\n  dof after:  {dof('dof_after')}")
    print(f"  NLL on those scenes {rec['nll_gain']:.4f} lower")
    for key, what in (("coverage_before", "before"), ("coverage_after", "after (fitted on these scenes)"),
                      ("coverage_cross_fitted", f"after, cross-fitted over {a.folds} folds")):
        if key in rec:
            miss = largest_miss(np.array(rec[key]))
            print(f"  ellipses hold, {what}: {pct(rec[key])}% (largest miss {miss:.1f} points)")
    print(f"wrote {a.out}")
    return 0


def cmd_predict(a) -> int:
    from ..data.scenes import SceneDataset
    from ..models.checkpoint import load_model
    from ..predict import check_predictions_path, predict_dataset, write_predictions

    check_predictions_path(a.out)  # before the predictions, not after
    if a.samples < 0:
        raise ConfigError(f"--samples {a.samples}: sampled trajectories per vehicle, at least 0")
    ds = scoring_checks(SceneDataset.load(a.data), a)
    model = load_model(a.checkpoint[0]) if len(a.checkpoint) == 1 else load_ensemble(a.checkpoint)
    df = predict_dataset(model, ds, a.split, samples=a.samples, sampler=a.sampler, seed=a.seed)
    out = write_predictions(df, a.out)
    extra = f", means and {a.samples} {a.sampler}-sampled trajectories per vehicle" if a.samples else ""
    print(f"wrote {len(df):,} predicted points ({df['scene'].nunique()} scenes{extra}) to {out}")
    return 0


def cmd_demo(a) -> int:
    from ..demo import run_demo

    run_demo(Path(a.out), minutes=a.minutes, seed=a.seed, train_minutes=a.train_minutes)
    return 0


def add_sampler_flag(s) -> None:
    from ..gaussian import SAMPLERS

    s.add_argument("--sampler", choices=list(SAMPLERS), default="trajectory",
                   help="trajectory: one normal draw per sampled trajectory, scaled by every step's Cholesky factor "
                        "(default); point: every point drawn on its own")


def add_adapt_flags(s, what: str) -> None:
    """--adapt-spread (help: ``what``) and its settings, for evaluate and replay; ``adapt_settings`` reads them."""
    s.add_argument("--adapt-spread", action="store_true", help=what)
    s.add_argument("--adapt-window", type=int, default=WINDOW, metavar="N",
                   help=f"with --adapt-spread: resolved errors kept per future step (default {WINDOW})")
    s.add_argument("--adapt-min", type=int, default=MIN_POINTS, metavar="N",
                   help=f"with --adapt-spread: errors every step needs before the model's own spread is replaced "
                        f"(default {MIN_POINTS})")
    s.add_argument("--adapt-method", choices=METHODS, default="quantiles",
                   help="with --adapt-spread: each step's t from its window's 68%% and 95%% quantiles, or by maximum "
                        "likelihood")
    s.add_argument("--adapt-refit-every", type=int, default=0, metavar="N",
                   help="with --adapt-spread: refit once N new errors (all steps together) have come in (default 0: "
                        "whenever any has)")


def adapt_settings(a):
    """The ``AdaptSpread`` the flags of ``add_adapt_flags`` ask for, or None without --adapt-spread."""
    from ..evaluation.adaptive import AdaptSpread

    check_adapt_flags(a)
    return (AdaptSpread(a.adapt_window, a.adapt_min, a.adapt_method, a.adapt_refit_every) if a.adapt_spread
            else None)


def register(sub) -> None:
    s = sub.add_parser("train", help="train GSTCN or a baseline on a prepared dataset (Lightning; resumable)")
    s.add_argument("--data", required=True, help="prepared .npz from `gstcn prepare`")
    s.add_argument("--run", required=True, help="run folder (config, checkpoints, metrics)")
    trained = registry.names(trained=True)
    s.add_argument("--model", choices=trained, default="gstcn",
                   help="; ".join(f"{n}: {registry.entry(n).about}" for n in trained))
    s.add_argument("--preset", choices=list(PRESETS), default="default",
                   help="paper: SGD lr 0.1 x0.1/80 epochs, 250 epochs, batch 128; default: Adam, early stopping; "
                        "quick: Adam, 15 epochs, batch 32, no early stopping; recipe: the recipe that generalised "
                        "best to unseen real scenes, meant with --extra-data (README, \"The recipe\")")
    s.add_argument("--epochs", type=int)
    s.add_argument("--batch-size", type=int)
    s.add_argument("--lr", type=float)
    s.add_argument("--seed", type=int)
    s.add_argument("--patience", type=int, help="early-stopping patience in epochs (0: off)")
    s.add_argument("--weight-decay", type=float, help="L2 weight decay of the optimizer")
    s.add_argument("--beta-nll", type=float,
                   help="training loss: each point's NLL weighted by det(Sigma)^(beta/2), held constant in the "
                        "gradient (beta-NLL; 0.5 e.g.), so that the wide far-horizon Gaussians' means are not "
                        "neglected (0: the plain NLL, the default)")
    s.add_argument("--ema", type=float,
                   help="decay per step of an exponential moving average of the weights (e.g. 0.999): validation and "
                        "the checkpoints hold the averaged weights (0: off, the default)")
    s.add_argument("--drop-neighbours", type=float, metavar="P",
                   help="augmentation: remove each vehicle but the centre one from a training scene with "
                        "probability P (0: off, the default)")
    s.add_argument("--smooth", type=float, metavar="P",
                   help="augmentation: smooth every track of a training scene (history and future each on its own, "
                        "local linear fits over 0.1-0.6 s) with probability P, so that the model sees tracker noise "
                        "of more than one level (0: off, the default; see --smooth-mode)")
    s.add_argument("--smooth-mode", choices=SMOOTH_MODES,
                   help="with --smooth: 'apart' (the default) smooths history and future each on its own, nothing "
                        "of the future in the input; 'whole' smooths each track as one, as recordings are smoothed "
                        "offline before they are published (the history's last points then hold some future)")
    s.add_argument("--main-repeat", type=int,
                   help="with --extra-data: --data's training scenes this many times per epoch (1: once, the "
                        "default), so that its scenes with every neighbour weigh more against sparse extra ones")
    s.add_argument("--extra-data", nargs="+", metavar="NPZ",
                   help="prepared datasets added to training only (e.g. the per-vehicle NGSIM rows, MONA, SUMO); "
                        "their scenes holding a vehicle id of --data's val/test scenes are dropped")
    s.add_argument("--keep-shared-ids", nargs="*", metavar="EXTRA",
                   help="keep extra scenes that share vehicle ids with --data's val/test scenes: of the --extra-data "
                        "sets named (other sites, simulated traffic), or of all of them when none is named")
    s.add_argument("--extra-val", action="store_true",
                   help="validate on the --extra-data sets' own val time blocks as well (those scenes are not "
                        "trained on; scenes sharing a vehicle id with any --data scene are left out)")
    s.add_argument("--mirror", type=float, help="augmentation: probability of mirroring a scene across the road")
    s.add_argument("--truncate", type=float,
                   help="augmentation: probability of cutting a vehicle's history to its last 1..T-1 points "
                        "(a vehicle entering sensor range)")
    s.add_argument("--speed-scale", type=float,
                   help="augmentation: stretch each scene along the road by 1 +- up to this (e.g. 0.1)")
    s.add_argument("--cosine", action=argparse.BooleanOptionalAction, default=None,
                   help="learning rate from --lr down to 0 along a cosine over the epochs (instead of halving it "
                        "when the validation NLL stops falling; on in --preset recipe, --no-cosine turns it off)")
    s.add_argument("--select", choices=SELECT_METRICS,
                   help="which epoch best.ckpt holds: lowest validation NLL (the default, except --preset recipe: "
                        "last), lowest validation RMSE of the means (average over the horizons), or the last epoch "
                        "(no choice on validation)")
    s.add_argument("--init-from", metavar="CKPT",
                   help="start from these weights (fine-tuning a pre-trained model of the same configuration)")
    s.add_argument("--resume", action="store_true", help="continue the run in --run from its last checkpoint")
    s.add_argument("--devices", default="auto", help="e.g. 1, 2, auto")
    s.add_argument("--accelerator", default="auto", help="cpu, gpu or auto")
    s.add_argument("--strategy", default="auto", help="e.g. ddp for multi-GPU / multi-process data parallel")
    s.add_argument("--num-nodes", type=int, default=1)
    s.add_argument("--max-time", help="stop at an epoch's end, before one that would end past DD:HH:MM:SS of this "
                                      "call (checkpoints kept; --resume goes on)")
    registry.add_model_flags(s, trained)
    s.set_defaults(fn=cmd_train)

    s = sub.add_parser("evaluate", help="RMSE table of trained checkpoints (GSTCN or baselines) against CV")
    s.add_argument("--checkpoint", nargs="+", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="the scenes scored (all: every scene of --data and every vehicle in them, for a file the "
                        "models never saw; refused where a checkpoint's run trained on any of its windows, "
                        "through any file its config.json names)")
    s.add_argument("--samples", type=int, default=5, help="K for best-of-K (0: means only)")
    add_sampler_flag(s)
    s.add_argument("--seed", type=int, default=0, help="sampling seed")
    s.add_argument("--no-cv", action="store_true", help="leave out the constant-velocity baseline")
    s.add_argument("--ensemble", action="store_true",
                   help="score the checkpoints as one predictor: their Gaussians' equal-weight mixture, "
                        "moment-matched (and the mixture itself, the row '... (mixture)')")
    s.add_argument("--by-site", action="store_true", help="also one table per site of the split (rows with a site)")
    s.add_argument("--by-maneuver", action="store_true",
                   help="also the means and calibration of the vehicles that keep and that change lane (more than "
                        "half a lane to the side at their last future point)")
    s.add_argument("--by-history", action="store_true",
                   help="also the means and calibration of the vehicles observed at every history point, of "
                        "those first seen during the history (entering sensor range) and of those with gaps")
    s.add_argument("--by-speed", action="store_true",
                   help="also the means and calibration of the vehicles by their speed at t0 (over the last 0.4 s): "
                        "below 5, 5-10, 10-15 and from 15 m/s, and those without the points to tell")
    s.add_argument("--by-past-cv", action="store_true",
                   help="also the means and calibration of the vehicles by how well constant velocity foresaw them "
                        "1 s ahead within their own history (RMS error): below 0.25, 0.25-0.5, 0.5-1 and from 1 m, "
                        "and those not observed throughout the history")
    s.add_argument("--entering", type=float, default=0.0, metavar="P",
                   help="robustness check: each fully observed vehicle other than the centre one keeps only its "
                        "last 1..15 history points with probability P (as if it entered sensor range; seeded by "
                        "--seed); every model sees the same cut scenes")
    add_adapt_flags(s, "recalibrate each predictor's spread causally from its own errors seen so far: the scenes "
                       "in time order, each step's ellipses from the latest --adapt-window errors already resolved "
                       "(means unchanged; README, Evaluation)")
    s.add_argument("--cross-fitted", action="store_true",
                   help="the checkpoints are one run per fold (gstcn prepare --folds K --fold k): score them as one "
                        "predictor on every fold's test windows, each window by the model that did not train on it "
                        "(its fold from the run's config.json; --data: any of the fold files)")
    s.add_argument("--bootstrap", type=int, default=0, metavar="R",
                   help="also 95%% intervals of the means' RMSE, ellipse coverage and NLL and of the best of K's "
                        "RMSE (each over every CV's means too, paired) from R resamples of the scenes' blocks of time "
                        "(e.g. 1000; 0: none; seeded by --seed)")
    s.add_argument("--bootstrap-block", type=float, default=None, metavar="S",
                   help="with --bootstrap: seconds per block of a recording's time axis, the unit resampled "
                        "(default: the --block the file's time split was cut in, else 60)")
    s.add_argument("--out", help="write the report as OUT.json, OUT.csv (RMSE table), OUT-calibration.csv, "
                                 "OUT-calibration-axes.csv, OUT-reliability.png and with --bootstrap "
                                 "OUT-intervals.csv (a .json / .csv suffix of OUT is dropped first)")
    s.set_defaults(fn=cmd_evaluate)

    s = sub.add_parser("calibrate", help="refit a Student-t model's degrees of freedom per step on held-out scenes "
                                         "(a new checkpoint; the network unchanged)")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", help="prepared .npz whose --split scenes the dof are fitted on (with the "
                                  "checkpoint's own predictions)")
    s.add_argument("--held-out", nargs="+", metavar="RUN.ckpt:DATA.npz",
                   help="instead of --data: fit on other runs' held-out windows, each run's predictions on the test "
                        "split of its file (e.g. cross-validation fold runs of each training source, gstcn prepare "
                        "--folds K --fold k); refused where a run trained on any of them")
    s.add_argument("--not-on", metavar="DATA.npz",
                   help="with --held-out: leave out the held-out windows of this file's test-split traffic (its "
                        "recording groups), to score the calibrated model on that split without dof fitted on it")
    s.add_argument("--jitter-tilt", type=float, default=None, metavar="SECONDS",
                   help="with --held-out (GSTCN): also fit the covariance's tilt by each vehicle's history jitter "
                        "at the future steps up to SECONDS (default 1, the recipe's; 0: the dof alone). Trackers "
                        "differ in how much their tracks jitter: a jittery one's near-horizon ellipses widen, a "
                        "quiet one's narrow (README, Training: gstcn calibrate)")
    s.add_argument("--split", default=None, choices=["train", "val", "test"],
                   help="with --data: the scenes to fit on (default val: scenes neither trained on nor tested on)")
    s.add_argument("--folds", type=int, default=0,
                   help="also the split's coverage cross-fitted over this many folds of its scenes (each fold "
                        "scored with the dof fitted on the others): the gain on scenes the fit did not see")
    s.add_argument("--out", required=True, help="the calibrated checkpoint (.ckpt)")
    s.set_defaults(fn=cmd_calibrate)

    s = sub.add_parser("predict", help="predictions in the source coordinates, as CSV or Parquet")
    s.add_argument("--checkpoint", required=True, nargs="+",
                   help="one checkpoint, or several: predicted as their ensemble (moment-matched mixture)")
    s.add_argument("--data", required=True)
    s.add_argument("--split", default="test", choices=["train", "val", "test", "all"],
                   help="the scenes predicted (all: as for evaluate, every scene of a file the models never saw)")
    s.add_argument("--out", required=True, help=".csv or .parquet")
    s.add_argument("--samples", type=int, default=0,
                   help="also K sampled trajectories per vehicle (rows with sample 1..K; the means have sample 0)")
    add_sampler_flag(s)
    s.add_argument("--seed", type=int, default=0, help="sampling seed")
    s.set_defaults(fn=cmd_predict)

    s = sub.add_parser("demo", help="simulate, prepare, train, evaluate against CV, plot: the main job")
    s.add_argument("--out", default="demo-output", help="folder for everything the demo writes")
    s.add_argument("--minutes", type=float, default=6.0, help="simulated minutes recorded")
    s.add_argument("--train-minutes", type=float, default=6.0, help="training time budget")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=cmd_demo)
