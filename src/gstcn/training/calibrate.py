"""Post-hoc calibration of a trained Student-t model: its degrees of freedom per future step refitted by
maximum likelihood on held-out scenes, its means and covariances (the network) unchanged; with
``calibrate_on_held_out`` a GSTCN also gets its jitter tilt (``models.common.JitterTilt``: the covariances of
the steps up to 1 s scaled by each vehicle's history jitter), fitted with the dof there (``fit_tilt``), the
means and the network still unchanged.

Why: the degrees of freedom are learned with the network on the training scenes, and the recipe's training
scenes are mostly the per-vehicle NGSIM rows, whose neighbours are sparse and whose errors have heavier tails
than scenes with every neighbour (docs/results/README.md, "Neighbours and the ellipses"). The tails' weight is
one number per step (``models.common.StudentDof``), so refitting it on scenes like those the model will be used on
changes nothing a deployed path computes but the shape of its ellipses, NLL and samples: every path reads
the dof from the model (``deploy.common.carry_dof``). The fit needs only the squared Mahalanobis distances
d2 of the true positions under the predicted covariances: with v dof the per-point NLL is, up to terms
free of v, log((v - 2) / v) + (v/2 + 1) log(1 + d2 / (v - 2)) (``gaussian.student_t_nll``).

``calibrate_checkpoint`` writes a new checkpoint (atomically, ``train.AtomicCheckpointIO``) with the refitted
dof and a record of what it was fitted on; with ``folds`` it also reports the coverage of the split's
scenes cross-fitted (each fold scored with the dof fitted on the others), an estimate of the gain on scenes
the fit did not see.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize, minimize_scalar

from .. import gaussian
from ..data.batching import scene_loader
from ..data.scenes import SceneDataset
from ..errors import ConfigError
from ..models.checkpoint import STATE_PREFIX, load_model, read_checkpoint
from ..models.common import PER_VEHICLE_UNSUPPORTED, history_jitter, log_sigma_factor_np, tilt_of
from ..predict import check_spec
from ..spec import spec_of
from .train import LAST, PREVIOUS, AtomicCheckpointIO

DOF_KEY = STATE_PREFIX + "student_dof.raw"
SLOPE_KEY, LOG_REF_KEY = STATE_PREFIX + "jitter_tilt.slope", STATE_PREFIX + "jitter_tilt.log_ref"
TILT_SECONDS = 1.0  # the recipe's tilt: the steps up to 1 s (docs/results/jitter-tilt/prereg.md)
RAW_BOUNDS = (-3.0, 6.0)  # StudentDof's clamp of log(dof - 2): dof in 2.05 .. 405
LEVELS = (0.68, 0.95)
RESUME_ONLY = ("optimizer_states", "lr_schedulers", "loops", "callbacks", "current_model_state")


def squared_distances(model, ds: SceneDataset, idx, batch_size: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """d2 [vehicles, F] of the true positions under the predicted covariances (NaN where there is no truth)
    and the position in ``idx`` of each row's scene [vehicles]."""
    d2, _, scene = distances_and_jitter(model, ds, idx, batch_size)
    return d2, scene


@torch.no_grad()
def distances_and_jitter(model, ds: SceneDataset, idx, batch_size: int = 128):
    """``squared_distances`` and each row's history jitter (``models.common.history_jitter``, m; NaN for a
    vehicle without one): (d2 [vehicles, F], jitter [vehicles], scene position [vehicles])."""
    rows, jit, scene = [], [], []
    start = 0
    for b in scene_loader(ds, idx, batch_size):
        d2 = gaussian.mahalanobis2(model(*b.inputs).double(), b.fut.double())
        d2 = torch.where(b.fut_mask, d2, torch.full_like(d2, float("nan")))
        keep = b.veh_mask.numpy()
        rows.append(d2.numpy()[keep])
        jit.append(history_jitter(b.hist, b.hist_mask).double().numpy()[keep])
        scene.append(np.broadcast_to(np.arange(start, start + len(b))[:, None], keep.shape)[keep])
        start += len(b)
    return np.concatenate(rows), np.concatenate(jit), np.concatenate(scene)


def dof_nll(v: float, d2: np.ndarray) -> float:
    """Mean NLL over the points d2 of the Student-t with v dof and the predicted covariance (terms free of v
    left out)."""
    return float(np.mean(np.log((v - 2) / v) + (v / 2 + 1) * np.log1p(d2 / (v - 2))))


def nll_points(d2: np.ndarray, dof: np.ndarray) -> float:
    """``dof_nll`` over every point of d2 [vehicles, F] with each step's dof (differences between two dof are
    differences of the full NLL: the terms left out are the same)."""
    cols = [c[~np.isnan(c)] for c in d2.T]
    return sum(dof_nll(v, c) * len(c) for v, c in zip(dof, cols)) / max(sum(len(c) for c in cols), 1)


def fit_dof(d2: np.ndarray) -> np.ndarray:
    """Per step, the dof (within StudentDof's bounds) that maximises the likelihood of the d2 [vehicles, F]."""
    out = []
    for col in d2.T:
        x = col[~np.isnan(col)]
        if len(x) == 0:
            raise ValueError("a future step without any true position to fit its degrees of freedom on")
        r = minimize_scalar(lambda a, x=x: dof_nll(2 + math.exp(a), x), bounds=RAW_BOUNDS, method="bounded",
                            options={"xatol": 1e-4})
        out.append(2 + math.exp(r.x))
    return np.array(out)


def log_factor(jitter: np.ndarray, slope: np.ndarray, log_ref: float) -> np.ndarray:
    """[vehicles, F]: log of each point's covariance factor (j / j_ref)^(2 slope_h) (``JitterTilt``, whose
    sigma factor is its square root, ``models.common.log_sigma_factor_np``); 0 for a vehicle without a jitter."""
    return 2 * log_sigma_factor_np(jitter, slope, log_ref)


def tilted_nll_points(d2: np.ndarray, dof: np.ndarray, lf: np.ndarray) -> float:
    """``nll_points`` with each point's covariance times exp(lf): the t's part at d2 / f plus log f (half the
    log-determinant of f times a 2x2 covariance); differences between fits are those of the full NLL."""
    pts = ~np.isnan(d2)
    extra = float(lf[pts].mean()) if pts.any() else 0.0
    return nll_points(d2 * np.exp(-lf), dof) + extra


def fit_tilt(d2: np.ndarray, jitter: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The jitter tilt's fit (``models.common.JitterTilt``): j_ref = exp(mean log j) over the rows with a
    jitter; at each step below ``steps`` the slope and the dof jointly by maximum likelihood (the full
    bivariate-t NLL, the covariance's factor included), at the others the dof alone (``fit_dof``) and slope
    0. -> (dof [F], slope [F], log_ref)."""
    has = ~np.isnan(jitter)
    if not has.any():
        raise ValueError("no held-out vehicle has a history jitter (three consecutive observed points) to fit "
                         "the jitter tilt on")
    log_ref = float(np.mean(np.log(jitter[has])))
    dof, slope = fit_dof(d2), np.zeros(d2.shape[1])
    for h in range(min(steps, d2.shape[1])):
        ok = ~np.isnan(d2[:, h])
        x, lj = d2[ok, h], log_factor(jitter[ok], np.ones(1), log_ref)[:, 0]  # lj: log f at slope 1

        def nll(p, x=x, lj=lj):  # the t's part at d2 / f plus log f, as tilted_nll_points
            v, lf = 2 + math.exp(float(np.clip(p[0], *RAW_BOUNDS))), p[1] * lj
            return dof_nll(v, x * np.exp(-lf)) + float(lf.mean())

        r = minimize(nll, [math.log(dof[h] - 2), 0.0], method="Nelder-Mead",
                     options={"maxiter": 4000, "xatol": 1e-6, "fatol": 1e-10})
        dof[h], slope[h] = 2 + math.exp(float(np.clip(r.x[0], *RAW_BOUNDS))), float(r.x[1])
    return dof, slope, log_ref


def inside(d2: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """[levels, vehicles, F]: is each point inside the t's ellipse of each level (``gaussian.ellipse_radius2``);
    a point without truth (NaN) is not."""
    r2 = np.stack([gaussian.ellipse_radius2(p, torch.as_tensor(dof)).numpy() for p in LEVELS])[:, None, :]
    return np.where(np.isnan(d2), np.inf, d2)[None] <= r2


def share(inside_: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """[levels, F] fraction of the points with truth that are inside."""
    return inside_.sum(1) / np.maximum((~np.isnan(d2)).sum(0), 1)


def coverage(d2: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """[levels, F] fraction of the points inside the t's ellipse of each level."""
    return share(inside(d2, dof), d2)


def largest_miss(cov: np.ndarray) -> float:
    """The largest |coverage - nominal| in points over the levels and steps."""
    return float(np.abs(cov - np.array(LEVELS)[:, None]).max() * 100)


def cross_fitted_coverage(d2: np.ndarray, scene: np.ndarray, folds: int) -> np.ndarray:
    """The coverage of every point with the dof fitted on the other folds' scenes (folds: contiguous blocks of
    the split's scenes, which come in time order, so that a fold shares few vehicle-moments with the rest)."""
    n = int(scene.max()) + 1
    if folds < 2 or folds > n:
        raise ConfigError(f"--folds {folds}: between 2 and the split's {n} scenes")
    fold = np.minimum(scene * folds // n, folds - 1)
    held_out = np.zeros((len(LEVELS),) + d2.shape, bool)
    for k in range(folds):
        held_out[:, fold == k] = inside(d2[fold == k], fit_dof(d2[fold != k]))
    return share(held_out, d2)


def _student_t_checkpoint(checkpoint: Path, out: Path | None = None) -> dict:
    """The checkpoint's contents, refused by name unless it is a bivariate Student-t with dof per step (and,
    with ``out``, unless ``out`` would replace it)."""
    ck = read_checkpoint(checkpoint)
    if DOF_KEY not in ck["state_dict"]:
        raise ConfigError(f"{checkpoint}: predicts Gaussians; calibrate refits a Student-t's degrees of freedom "
                          "(train with --distribution student-t, as --preset recipe does)")
    if ck["state_dict"][DOF_KEY].dim() != 1:
        raise ConfigError(f"{checkpoint}: predicts independent-axes t's (--distribution student-t-axes); calibrate "
                          "refits the bivariate Student-t's degrees of freedom only")
    if any(k.startswith(STATE_PREFIX + "dof_head.") for k in ck["state_dict"]):  # before the pass over the split
        raise ConfigError(f"{checkpoint}: {PER_VEHICLE_UNSUPPORTED}")
    if out is not None and out.resolve() == checkpoint.resolve():
        raise ConfigError(f"{out}: the calibrated checkpoint must not replace the one it was made from")
    if out is not None and out.parent.name == "checkpoints" and out.name in (LAST, PREVIOUS, "best.ckpt"):
        # a model to use written over a run's own files: its resume state (or its best epoch) would be gone
        raise ConfigError(f"{out}: a training run's own checkpoint; write the calibrated one beside the run "
                          f"instead (e.g. {out.parent.parent / 'calibrated.ckpt'})")
    return ck


def _check_held_out(checkpoint: Path, data, split: str, ds, idx) -> None:
    """The scenes fitted on must be held out from the checkpoint's training: refused where its run (or its
    pre-training) trained on any of them (a fit on training scenes is overconfident's mirror: tails fitted
    to errors the model learnt to make small); a checkpoint without its run folder's config cannot be
    checked (no config.json, a file it trained on moved, a pre-training unknown), which is said."""
    from ..evaluation.crossfit import trained_on_windows

    try:
        seen = trained_on_windows(checkpoint, ds, idx, own_splits=("train",))  # (its val split: the default here)
    except ConfigError as exc:  # trained_on_windows refuses where it cannot check: here that is a warning
        print(f"warning: that the {split} scenes of {data} are held out from {checkpoint} is not checked: {exc}",
              file=sys.stderr)
        return
    if seen is not None:
        f, n = seen
        raise ConfigError(f"{checkpoint}: its run trained on {n} of the {len(idx)} {split} windows of {data} "
                          f"(through {f}); calibrate fits on scenes the model has not seen")


def _write_calibrated(ck: dict, dof: np.ndarray, rec: dict, out: Path, tilt=None) -> None:
    """``tilt``: (slope [F], log_ref) to write into a model that has a jitter tilt (None: leave its own)."""
    state = dict(ck["state_dict"])
    state[DOF_KEY] = torch.log(torch.as_tensor(dof, dtype=state[DOF_KEY].dtype) - 2).clamp(*RAW_BOUNDS)
    if tilt is not None:
        state[SLOPE_KEY] = torch.as_tensor(tilt[0], dtype=torch.float32)
        state[LOG_REF_KEY] = torch.tensor(float(tilt[1]), dtype=torch.float32)
    # a model to use, not a run to resume: the optimizer, loop and callback states (EMA's raw weights among
    # them, which hold the old dof) are left out, so nothing can bring the old dof back
    ck = {k: v for k, v in ck.items() if k not in RESUME_ONLY}
    ck.update(state_dict=state, calibration=rec)
    AtomicCheckpointIO().save_checkpoint(ck, out)  # the project's one checkpoint writer (temporary + rename)


def calibrate_checkpoint(checkpoint, data, out, split: str = "val", folds: int = 0) -> dict:
    """Refit the dof of ``checkpoint`` (a Student-t model) on ``split`` of the prepared ``data`` and write
    the result to ``out``. Returns the record kept in the new checkpoint (``ck["calibration"]``): data,
    split, scenes, vehicles, the dof before and after, the split's coverage and NLL with each and, with
    ``folds``, its cross-fitted coverage."""
    checkpoint, out = Path(checkpoint), Path(out)
    ck = _student_t_checkpoint(checkpoint, out)
    model = load_model(checkpoint)
    ds = SceneDataset.load(data)
    check_spec(model, ds, data)
    idx = ds.indices(split)
    if len(idx) == 0:
        raise ValueError(f"{data}: its {split} split is empty; calibrate fits on held-out scenes")
    _check_held_out(checkpoint, data, split, ds, idx)
    d2, scene = squared_distances(model, ds, idx)
    before = gaussian.fixed_dof(model).numpy()
    after = fit_dof(d2)
    rec = {"data": str(data), "split": split, "scenes": int(len(idx)), "vehicles": int(len(d2)),
           "points": int((~np.isnan(d2)).sum()), "from": str(checkpoint),
           "dof_before": before.round(4).tolist(), "dof_after": after.round(4).tolist(),
           "levels": list(LEVELS)}
    for name, dof in (("before", before), ("after", after)):
        rec[f"coverage_{name}"] = coverage(d2, dof).round(4).tolist()
    rec["nll_gain"] = round(nll_points(d2, before) - nll_points(d2, after), 4)
    tilt = tilt_of(model)
    if tilt is not None:  # the distances are of the tilted covariances, and the tilt is kept with the new dof
        rec["jitter_tilt_kept"] = {"slope": tilt.slope.tolist(), "log_ref": float(tilt.log_ref)}
    if folds:
        rec["folds"] = folds
        rec["coverage_cross_fitted"] = cross_fitted_coverage(d2, scene, folds).round(4).tolist()
    _write_calibrated(ck, after, rec, out)
    return rec


def test_traffic(data) -> set:
    """The recordings whose traffic ``data``'s test split is of: every recording of a recording group that
    holds one of its test scenes (files that repeat each other's vehicle-moments are one group)."""
    ds = SceneDataset.load(data)
    g, _ = ds.recording_groups()
    held = set(g[np.unique(ds.sc_rec[ds.indices("test")])].tolist())
    return {r for r, k in zip(ds.recordings, g.tolist()) if k in held}


def held_out_distances(run, data, cache: dict | None = None, leave_out: set = frozenset(),
                       spec=None, keys: dict | None = None) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray]:
    """d2 [vehicles, F] of the true positions of ``data``'s test split under the predictions of the run
    ``run`` (a checkpoint of a bivariate Student-t with dof per step; a jitter tilt of its own switched off),
    that run's own dof, a record and each row's history jitter [vehicles].
    Refused by name where the run trained on any of those windows: through its ``--data``'s train or val
    split, or anywhere in its extra data or in what its pre-training stages or ``--init-from`` run trained on
    (read from the runs' config.json, as ``gstcn evaluate --cross-fitted`` reads them); or where its config is
    not there to say. ``leave_out``: recordings whose windows are not scored (``calibrate_on_held_out``'s
    ``not_on``); ``spec``: the scene spec the run must have (that of the model to be calibrated); ``cache`` /
    ``keys``: the datasets / training files' window keys already read (runs that share their data)."""
    from ..evaluation.crossfit import trained_on_windows

    run, data = Path(run), Path(data)
    cache = {} if cache is None else cache
    load = lambda p: cache.setdefault(str(Path(p).resolve()), SceneDataset.load(p) if Path(p).exists() else None)
    _student_t_checkpoint(run)
    model = load_model(run)
    if spec is not None and spec_of(model) != spec:
        raise ConfigError(f"--held-out {run}: its scene spec ({spec_of(model)}) is not that of the model to "
                          f"calibrate ({spec}): its windows say nothing of that model's tails")
    ds = load(data)
    if ds is None:
        raise ConfigError(f"--held-out {run}:{data}: {data} does not exist")
    check_spec(model, ds, data)
    idx = ds.indices("test")
    if len(idx) == 0:
        raise ValueError(f"--held-out {run}:{data}: {data}'s test split is empty (the run's held-out windows)")
    try:
        leak = trained_on_windows(run, ds, idx, keys)
    except ConfigError as e:
        raise ConfigError(f"--held-out {e}") from None
    if leak:
        raise ConfigError(f"--held-out {run}:{data}: the run trained on {leak[1]} of {data}'s {len(idx)} test "
                          f"windows (through {leak[0]}): they are not held out from it")
    rec_names = np.asarray(ds.recordings, dtype=object)[ds.sc_rec[idx]]
    keep = np.array([r not in leave_out for r in rec_names], bool)
    tilt = tilt_of(model)
    if tilt is not None:  # the network's own covariances are what a new fit starts from
        tilt.clear()
    if keep.any():
        d2, jitter, _ = distances_and_jitter(model, ds, idx[keep])
    else:
        d2, jitter = np.zeros((0, ds.spec.fut_steps)), np.zeros(0)
    own = gaussian.fixed_dof(model).numpy()
    rec = {"checkpoint": str(run), "data": str(data), "scenes": int(keep.sum()), "vehicles": int(len(d2)),
           "points": int((~np.isnan(d2)).sum()), "dof_own": own.round(4).tolist()}
    if tilt is not None:
        rec["own_jitter_tilt_left_out"] = True
    if not keep.all():
        rec["scenes_left_out"] = int((~keep).sum())
    return d2, own, rec, jitter


def calibrate_on_held_out(checkpoint, pairs, out, not_on=None, tilt_seconds: float = TILT_SECONDS) -> dict:
    """Refit the dof of ``checkpoint`` on the held-out windows of other runs of its recipe: ``pairs`` of
    (run checkpoint, the prepared file whose test split that run did not train on), e.g. cross-validation
    fold runs (``gstcn prepare --folds K --fold k``) of each source the recipe trains on. Every pair's d2 under
    its own run's predictions are pooled (by points) and one set of dof per step fitted to them; ``checkpoint``
    gets those dof (its network unchanged) in ``out``. A GSTCN also gets its jitter tilt
    (``models.common.JitterTilt``) fitted with the dof at the steps up to ``tilt_seconds`` (0: no tilt, as
    before the tilt; any tilt the checkpoint had is replaced). The record: each pair's scenes, vehicles and
    coverage with its run's own dof and with the fitted ones, the pooled coverage and NLL gain over the runs'
    own dof (and, with the tilt, over the dof fitted alone).

    ``not_on``: a prepared file the calibrated model is to be scored on; the held-out windows of its test
    split's traffic (``test_traffic``) are left out of the fit, so that score is not of dof fitted on it."""
    checkpoint, out = Path(checkpoint), Path(out)
    ck = _student_t_checkpoint(checkpoint, out)
    if not pairs:
        raise ConfigError("--held-out: give at least one RUN.ckpt:DATA.npz pair")
    if not (math.isfinite(tilt_seconds) and tilt_seconds >= 0):
        raise ConfigError(f"--jitter-tilt {tilt_seconds}: seconds >= 0 (0: no tilt)")
    named = [(str(Path(r).resolve()), str(Path(d).resolve())) for r, d in pairs]
    if len(set(named)) < len(named):
        raise ConfigError("--held-out: a RUN.ckpt:DATA.npz pair is given twice (its windows would count twice)")
    target = load_model(checkpoint)
    has_tilt = hasattr(target, "jitter_tilt")  # GSTCN; the baselines have the dof only
    steps = min(int(round(tilt_seconds / target.spec.dt)), target.spec.fut_steps) if has_tilt else 0
    if tilt_seconds > 0 and has_tilt and steps == 0:
        raise ConfigError(f"--jitter-tilt {tilt_seconds}: shorter than one future step ({target.spec.dt:g} s)")
    cache, keys = {}, {}
    leave_out = test_traffic(not_on) if not_on else set()
    parts = [held_out_distances(run, data, cache, leave_out, target.spec, keys) for run, data in pairs]
    emptied = [r for d2, _, r, _ in parts if not len(d2)]  # every window of its file's test split left out
    parts = [p for p in parts if len(p[0])]
    if not parts:
        raise ConfigError(f"--held-out: no held-out window is left outside the test traffic of {not_on}")
    pooled_d2 = np.concatenate([d2 for d2, _, _, _ in parts])
    pooled_j = np.concatenate([j for _, _, _, j in parts])
    dof_alone = fit_dof(pooled_d2)
    after, slope, log_ref = fit_tilt(pooled_d2, pooled_j, steps) if steps else (dof_alone, None, 0.0)
    zeros = [np.zeros_like(d2) for d2, _, _, _ in parts]
    lf = [log_factor(j, slope, log_ref) for _, _, _, j in parts] if steps else zeros
    for (d2, own, r, _), f in zip(parts, lf):
        r["coverage_own"] = coverage(d2, own).round(4).tolist()
        r["coverage_after"] = coverage(d2 * np.exp(-f), after).round(4).tolist()
    pts = [r["points"] for _, _, r, _ in parts]
    mean = lambda vals: sum(v * n for v, n in zip(vals, pts)) / sum(pts)
    nll_own = mean([nll_points(d2, own) for d2, own, _, _ in parts])
    nll_after = mean([tilted_nll_points(d2, after, f) for (d2, _, _, _), f in zip(parts, lf)])
    hits = lambda dofs, fs: np.concatenate([inside(d2 * np.exp(-f), v) for (d2, _, _, _), v, f in zip(parts, dofs, fs)],
                                           axis=1)
    rec = {"held_out": [r for _, _, r, _ in parts], "from": str(checkpoint), "levels": list(LEVELS),
           "horizon_steps": list(target.spec.horizon_steps), "horizons_s": list(target.spec.horizons_s),
           "vehicles": int(len(pooled_d2)), "points": int(sum(pts)),
           "dof_before": gaussian.fixed_dof(target).numpy().round(4).tolist(), "dof_after": after.round(4).tolist(),
           "coverage_own": share(hits([own for _, own, _, _ in parts], zeros), pooled_d2).round(4).tolist(),
           "coverage_after": share(hits([after] * len(parts), lf), pooled_d2).round(4).tolist(),
           "nll_gain_over_own": round(nll_own - nll_after, 4)}
    if steps:
        nll_alone = mean([nll_points(d2, dof_alone) for d2, _, _, _ in parts])
        rec["jitter_tilt"] = {
            "seconds": tilt_seconds, "steps": steps, "slope": slope.round(4).tolist(), "log_ref": round(log_ref, 6),
            "j_ref_m": round(math.exp(log_ref), 5), "vehicles_without_jitter": int(np.isnan(pooled_j).sum()),
            "dof_fitted_alone": dof_alone.round(4).tolist(),
            "coverage_dof_alone": share(hits([dof_alone] * len(parts), zeros), pooled_d2).round(4).tolist(),
            "nll_gain_over_dof_alone": round(nll_alone - nll_after, 4)}
    elif has_tilt:
        rec["jitter_tilt"] = None  # asked for none (--jitter-tilt 0): any the checkpoint had is removed
    if not_on:
        rec["not_on"] = {"data": str(not_on), "recordings_left_out": sorted(leave_out),
                         "pairs_left_out_whole": [f"{r['checkpoint']}:{r['data']}" for r in emptied]}
    tilt = None if not has_tilt else (slope if steps else np.zeros(target.spec.fut_steps), log_ref)
    _write_calibrated(ck, after, rec, out, tilt)
    return rec
