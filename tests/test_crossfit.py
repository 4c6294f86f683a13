"""Folds of a split (`gstcn prepare --folds K --fold k`) and their models scored as one (`gstcn evaluate
--cross-fitted`): the folds' test splits partition the windows, and the pooled score is exactly each fold's
own score added up."""
import json

import numpy as np
import pytest

from conftest import weaving_tracks
from gstcn.data.scenes import SPLITS, SplitConfig, assign_splits
from gstcn.errors import ConfigError


@pytest.fixture(scope="module")
def folds(tmp_path_factory):
    """Two fold files of 60 s of synthetic traffic in 10 s blocks, and a one-epoch GSTCN run on each (a
    Student-t per step, so that each fold run has dof of its own)."""
    from gstcn.cli import main
    from gstcn.data.ngsim import write_ngsim

    d = tmp_path_factory.mktemp("folds")
    raw = d / "traffic.txt"
    write_ngsim(weaving_tracks(seconds=60.0), raw, layout="txt")
    files, ckpts = [], []
    for k in (0, 1):
        f = d / f"f{k}.npz"
        assert main(["prepare", str(raw), "--out", str(f), "--block", "10", "--folds", "2", "--fold", str(k)]) == 0
        assert main(["train", "--data", str(f), "--run", str(d / f"run{k}"), "--epochs", "1", "--patience", "0",
                     "--batch-size", "16", "--distribution", "student-t"]) == 0
        files.append(f)
        ckpts.append(d / f"run{k}" / "checkpoints" / "last.ckpt")
    return d, files, ckpts


def test_folds_partition_the_blocks_and_each_fold_keeps_its_splits_apart(tiny_data):
    from gstcn.data.scenes import SceneDataset

    ds = SceneDataset.load(tiny_data[1])  # a copy: the fixture's dataset is shared
    key, crosses = ds.time_blocks(10.0)
    tests = []
    for k in range(3):
        assign_splits(ds, SplitConfig(method="time", block_seconds=10.0, folds=3, fold=k, seed=2))
        for i in range(len(SPLITS)):  # no block in two splits of one fold
            for j in range(i + 1, len(SPLITS)):
                assert not set(key[ds.split == i].tolist()) & set(key[ds.split == j].tolist())
        assert (ds.split[crosses] == -1).all()
        assert (ds.split == 1).any() and (ds.split == 0).any()
        tests.append(ds.split == 2)
    tests = np.array(tests)
    assert (tests.sum(0) == (~crosses).astype(int)).all()  # every window not across a boundary: test in one fold
    with pytest.raises(ConfigError, match="--folds must be 0"):
        SplitConfig(folds=1)
    with pytest.raises(ConfigError, match="--fold one of"):
        SplitConfig(folds=3, fold=3)
    with pytest.raises(ConfigError, match="--test-sites"):
        SplitConfig(folds=3, test_sites=("X",))
    with pytest.raises(ConfigError, match="--fold one of"):
        SplitConfig(fold=2)  # a fold without --folds
    with pytest.raises(ConfigError, match="only 4 keys"):
        assign_splits(ds, SplitConfig(method="time", block_seconds=10.0, folds=5))


def test_cross_fitted_score_is_the_folds_own_scores_pooled(folds, capsys):
    from gstcn.cli import main
    from gstcn.data.scenes import SceneDataset

    d, files, ckpts = folds
    n_test = [int((SceneDataset.load(f).split == 2).sum()) for f in files]
    own = []
    for k in (0, 1):
        assert main(["evaluate", "--checkpoint", str(ckpts[k]), "--data", str(files[k]), "--samples", "0", "--no-cv",
                     "--out", str(d / f"own{k}")]) == 0
        own.append(json.loads((d / f"own{k}.json").read_text())["results"]["GSTCN"]["mean"])
    assert main(["evaluate", "--checkpoint", *map(str, ckpts), "--data", str(files[0]), "--cross-fitted",
                 "--samples", "0", "--bootstrap", "100", "--bootstrap-block", "10", "--out", str(d / "cf")]) == 0
    rep = json.loads((d / "cf.json").read_text())
    assert rep["scenes"] == sum(n_test) and rep["cross_fitted"]["checkpoints"] == list(map(str, ckpts))
    cf = rep["results"]["GSTCN (cross-fitted, 2 folds)"]["mean"]
    # at the last horizon the report counts the points, so the pooled RMSE and coverage follow from the folds'
    n = np.array([m["vehicle_points_at_horizon"] for m in own])
    assert cf["vehicle_points_at_horizon"] == n.sum()
    r = np.array([m["rmse"][-1] for m in own])
    assert cf["rmse"][-1] == pytest.approx(np.sqrt((n * r ** 2).sum() / n.sum()), rel=1e-6)
    c = np.array([m["coverage"]["0.68"][-1] for m in own])
    assert cf["coverage"]["0.68"][-1] == pytest.approx((n * c).sum() / n.sum(), rel=1e-6)
    # each fold run's own dof by its fold (no single "dof": the runs learned different ones), also when the
    # checkpoints come in another order
    assert "dof" not in cf and cf["dof_per_fold"] == {"0": own[0]["dof"], "1": own[1]["dof"]}
    assert cf["dof_per_fold"]["0"] != cf["dof_per_fold"]["1"]
    assert main(["evaluate", "--checkpoint", *map(str, ckpts[::-1]), "--data", str(files[0]), "--cross-fitted",
                 "--samples", "0", "--no-cv", "--out", str(d / "cf-rev")]) == 0
    rev = json.loads((d / "cf-rev.json").read_text())["results"]["GSTCN (cross-fitted, 2 folds)"]["mean"]
    assert rev["dof_per_fold"] == cf["dof_per_fold"] and rev["rmse"] == pytest.approx(cf["rmse"])
    # the CVs are scored on the same windows, and the intervals pair them
    assert "CV (last 2 points)" in rep["results"] and "CV (last 2 points)" in cf["intervals"]["ratio_to"]
    assert "cross-fitted, 2 folds" in capsys.readouterr().out


def test_cross_fitted_refuses_folds_that_overlap_or_another_split(folds, capsys):
    from gstcn.cli import main

    _, files, ckpts = folds
    assert main(["evaluate", "--checkpoint", str(ckpts[0]), str(ckpts[0]), "--data", str(files[0]),
                 "--cross-fitted", "--samples", "0"]) != 0
    assert "must not overlap" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", *map(str, ckpts), "--data", str(files[0]), "--cross-fitted",
                 "--split", "val", "--samples", "0"]) != 0
    assert "not with --ensemble or another --split" in capsys.readouterr().err


def _copied_run(src_ckpt, d, name, **config):
    """A copy of a run folder whose config.json says ``config`` (e.g. another ``data``), for the refusals."""
    import shutil

    run = src_ckpt.parent.parent
    dst = d / name
    shutil.copytree(run, dst)
    cfg = json.loads((dst / "config.json").read_text())
    for k, v in config.items():
        if k == "extra_data":
            cfg["train"]["extra_data"] = v
        else:
            cfg[k] = v
    (dst / "config.json").write_text(json.dumps(cfg))
    return dst / "checkpoints" / "last.ckpt"


def test_cross_fitted_refuses_missing_or_mismatched_folds_and_leaks(folds, capsys):
    from gstcn.cli import main

    d, files, ckpts = folds
    raw = d / "traffic.txt"
    three = d / "three.npz"
    plain = d / "plain.npz"
    assert main(["prepare", str(raw), "--out", str(three), "--block", "10", "--folds", "3", "--fold", "1"]) == 0
    assert main(["prepare", str(raw), "--out", str(plain), "--block", "10"]) == 0
    capsys.readouterr()
    cases = [
        (_copied_run(ckpts[1], d, "r-three", data=str(three)), "is not that of the first fold's"),
        (_copied_run(ckpts[1], d, "r-plain", data=str(plain)), "was not prepared as a fold"),
        (_copied_run(ckpts[1], d, "r-leak", extra_data=[str(files[0])]), "also trained on"),
    ]
    for second, message in cases:
        assert main(["evaluate", "--checkpoint", str(ckpts[0]), str(second), "--data", str(files[0]),
                     "--cross-fitted", "--samples", "0", "--no-cv"]) != 0
        assert message in capsys.readouterr().err, message
    # a fold missing: fold 1 of 2 given as if it were a third fold's partner
    assert main(["evaluate", "--checkpoint", str(ckpts[0]), "--data", str(files[0]), "--cross-fitted",
                 "--samples", "0"]) != 0
    assert "several checkpoints" in capsys.readouterr().err


def test_cross_fitted_per_vehicle_dof_percentiles_come_from_every_fold(tiny_data):
    """Per-vehicle dof members (``student-t-vehicle``): the percentiles are over the vehicles of every fold,
    each read with its own member's dof (the family is the members', the wrapper has none)."""
    import torch

    from gstcn.evaluation.crossfit import CrossFitted
    from gstcn.evaluation.evaluate import evaluate_predictor
    from gstcn.models.registry import build_model

    _, _, ds = tiny_data
    members = []
    for offset in (-2.0, 2.0):  # log(dof - 2) shifted: about 2.3 and 9.2 at every step
        torch.manual_seed(0)
        m = build_model("gstcn", {"distribution": "student-t-vehicle"}).eval()
        with torch.no_grad():
            m.dof_head.weight.zero_()
            m.dof_head.bias.fill_(offset)
        members.append(m)
    idx = ds.indices("test")
    fold_of = np.full(len(ds), -1)
    fold_of[idx] = np.arange(len(idx)) % 2
    cf = CrossFitted(members, fold_of)
    out = evaluate_predictor(cf, ds, idx, k=0)["mean"]
    low, high = (evaluate_predictor(m, ds, idx[fold_of[idx] == j], k=0)["mean"]["dof_per_vehicle"]["median"]
                 for j, m in enumerate(members))
    q = out["dof_per_vehicle"]
    assert max(low) < min(high)  # the two members' dof are far apart
    for lo_, hi_, p10, p90 in zip(low, high, q["p10"], q["p90"]):
        assert p10 == pytest.approx(lo_, rel=0.2) and p90 == pytest.approx(hi_, rel=0.2)


def test_cross_fitted_refuses_fold_runs_of_two_t_families(folds, monkeypatch):
    """A bivariate t and an independent-axes t are two predictive families (their dof [F] and [F, 2]): fold
    runs of both are not one recipe's models, and are refused by name."""
    from gstcn.data.scenes import SceneDataset
    from gstcn.evaluation import crossfit
    from gstcn.models import checkpoint
    from gstcn.models.registry import build_model

    d, files, ckpts = folds
    real = checkpoint.load_model
    monkeypatch.setattr(checkpoint, "load_model", lambda c: build_model("gstcn", {"distribution": "student-t-axes"})
                        if str(c) == str(ckpts[1]) else real(c))
    with pytest.raises(ConfigError, match="differ in model or predictive distribution.*student-t-axes"):
        crossfit.cross_fitted([str(c) for c in ckpts], SceneDataset.load(files[0]), str(files[0]))


def test_calibrate_on_held_out_fits_the_fold_runs_pooled_windows_and_refuses_seen_ones(folds, tiny_data, tmp_path,
                                                                                         capsys):
    """``gstcn calibrate --held-out RUN:DATA ...``: the dof fitted on every pair's test windows under its own
    run's predictions, pooled (the same as fitting by hand on those distances), given to the target
    checkpoint with its network unchanged; a pair whose run trained on those windows is refused by name."""
    import torch

    from gstcn import gaussian
    from gstcn.cli import main
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset
    from gstcn.models.checkpoint import load_model, read_checkpoint
    from gstcn.training.calibrate import fit_dof, squared_distances

    d, files, ckpts = folds
    out = tmp_path / "cal.ckpt"
    pairs = [f"{c}:{f}" for c, f in zip(ckpts, files)]
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", *pairs, "--jitter-tilt", "0",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "held-out vehicles of 2 run(s)" in printed and "at 1 / 2 / 3 / 4 / 5 s" in printed
    d2 = []
    for c, f in zip(ckpts, files):
        ds = SceneDataset.load(f)
        d2.append(squared_distances(load_model(c).eval(), ds, ds.indices("test"))[0])
    want = fit_dof(np.concatenate(d2))
    np.testing.assert_allclose(gaussian.fixed_dof(load_model(out)).numpy(), want, rtol=1e-5)
    rec = read_checkpoint(out)["calibration"]
    assert [r["vehicles"] for r in rec["held_out"]] == [len(x) for x in d2]
    assert rec["vehicles"] == sum(map(len, d2)) and np.array(rec["coverage_after"]).shape == (2, 25)
    before, after = load_model(ckpts[0]).eval(), load_model(out).eval()
    ds0 = SceneDataset.load(files[0])
    b = next(iter(scene_loader(ds0, ds0.indices("test"), 16)))
    with torch.no_grad():
        torch.testing.assert_close(after(*b.inputs), before(*b.inputs))
    assert rec["jitter_tilt"] is None  # --jitter-tilt 0: the dof alone, as before the tilt
    # --not-on: the held-out windows of that file's test traffic (here the one recording of every fold) are
    # left out; another recording's file leaves none out
    capsys.readouterr()
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", *pairs, "--not-on", str(files[0]),
                 "--out", str(tmp_path / "none.ckpt")]) == 2
    assert "no held-out window is left" in capsys.readouterr().err
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", *pairs, "--not-on", str(tiny_data[1]),
                 "--jitter-tilt", "0", "--out", str(tmp_path / "other.ckpt")]) == 0
    other = read_checkpoint(tmp_path / "other.ckpt")["calibration"]
    assert other["not_on"]["recordings_left_out"] and other["dof_after"] == rec["dof_after"]
    assert not set(other["not_on"]["recordings_left_out"]) & set(SceneDataset.load(files[0]).recordings)
    # run 0 trained on fold 1's windows (its train split is the other fold): not held out from it
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{ckpts[0]}:{files[1]}",
                 "--out", str(tmp_path / "leak.ckpt")]) == 2
    err = capsys.readouterr().err
    assert "trained on" in err and "not held out" in err and not (tmp_path / "leak.ckpt").exists()
    # one of --data / --held-out; a pair needs its colon; a run without its config cannot be checked
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "one of the two" in capsys.readouterr().err
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", str(ckpts[0]),
                 "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "RUN.ckpt:DATA.npz" in capsys.readouterr().err
    alone = tmp_path / "alone.ckpt"
    alone.write_bytes(ckpts[1].read_bytes())
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{alone}:{files[1]}",
                 "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "no config.json" in capsys.readouterr().err


def test_calibrate_on_held_out_fits_the_jitter_tilt_by_default(folds, tmp_path, capsys):
    """By default (the recipe's, ``--jitter-tilt 1``) a GSTCN also gets its jitter tilt at the steps up to
    1 s, fitted with the dof there on the pooled held-out windows (``fit_tilt`` on each row's history
    jitter, by hand here); the dof after 1 s are the dof-alone fit's; the means are unchanged and the sigmas
    scaled by the fitted factor. A tilt of the pairs' own runs is left out of the distances; --jitter-tilt
    is refused without --held-out and below 0."""
    import torch

    from gstcn import gaussian
    from gstcn.cli import main
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset
    from gstcn.models.checkpoint import load_model, read_checkpoint
    from gstcn.models.common import history_jitter
    from gstcn.training.calibrate import distances_and_jitter, fit_dof, fit_tilt

    d, files, ckpts = folds
    out = tmp_path / "tilt.ckpt"
    pairs = [f"{c}:{f}" for c, f in zip(ckpts, files)]
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", *pairs, "--out", str(out)]) == 0
    assert "jitter tilt at the steps up to 1 s" in capsys.readouterr().out
    rows = [distances_and_jitter(load_model(c).eval(), ds, ds.indices("test"))
            for c, ds in ((c, SceneDataset.load(f)) for c, f in zip(ckpts, files))]
    d2, j = np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows])
    dof, slope, log_ref = fit_tilt(d2, j, 5)
    model = load_model(out).eval()
    np.testing.assert_allclose(gaussian.fixed_dof(model).numpy(), dof, rtol=1e-4)
    np.testing.assert_allclose(dof[5:], fit_dof(d2)[5:], rtol=1e-6)
    np.testing.assert_allclose(model.jitter_tilt.slope.numpy(), slope, atol=1e-6)
    assert (slope[5:] == 0).all() and (slope[:5] != 0).all()
    rec = read_checkpoint(out)["calibration"]["jitter_tilt"]
    assert rec["steps"] == 5 and rec["log_ref"] == pytest.approx(log_ref, abs=1e-5)
    before = load_model(ckpts[0]).eval()
    ds0 = SceneDataset.load(files[0])
    b = next(iter(scene_loader(ds0, ds0.indices("test"), 16)))
    with torch.no_grad():
        p0, p1 = before(*b.inputs), model(*b.inputs)
    torch.testing.assert_close(p1[..., :2], p0[..., :2])
    jj = history_jitter(b.hist, b.hist_mask)
    ok = ~torch.isnan(jj) & b.veh_mask
    factor = torch.exp(torch.as_tensor(slope[:5], dtype=torch.float32)
                       * (torch.log(jj[ok]) - log_ref)[:, None])
    torch.testing.assert_close(p1[..., :5, 2][ok] / p0[..., :5, 2][ok], factor, rtol=1e-4, atol=1e-5)
    # the calibrated model as a pair's run: its own tilt does not enter the distances (the same fit)
    again = tmp_path / "again.ckpt"
    tilted_run = ckpts[0].parent / "tilted.ckpt"
    tilted_run.write_bytes(out.read_bytes())
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{tilted_run}:{files[0]}",
                 f"{ckpts[1]}:{files[1]}", "--out", str(again)]) == 0
    np.testing.assert_allclose(load_model(again).jitter_tilt.slope.numpy(), slope, atol=1e-4)
    capsys.readouterr()
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--data", str(files[0]), "--jitter-tilt", "1",
                 "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "--jitter-tilt is fitted with a --held-out fit" in capsys.readouterr().err
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", *pairs, "--jitter-tilt", "-1",
                 "--out", str(tmp_path / "x.ckpt")]) == 2
    assert "seconds >= 0" in capsys.readouterr().err


def test_held_out_reads_a_fine_tuned_runs_stages(folds, tmp_path, capsys):
    """A run fine-tuned from another (``--init-from``): its config's stages name the pre-training run's data
    and extra data and, last, its own data again. Its own data is checked as its own (train and val), once;
    a stage's extra file holding the windows refuses the pair; a missing --init-from checkpoint with no
    stages recorded cannot be checked and is refused."""
    from gstcn.cli import main
    from gstcn.models.checkpoint import trained_on

    d, files, ckpts = folds
    own = str(files[0].resolve())
    fine = _copied_run(ckpts[0], d, "r-fine", stages=[{"data": str(files[0]), "train": {"extra_data": []}},
                                                      {"data": own, "init_from": "gone.ckpt"}])
    cfg_path = fine.parent.parent / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["train"]["init_from"] = str(d / "gone.ckpt")
    cfg_path.write_text(json.dumps(cfg))
    assert trained_on(fine).count(files[0].resolve()) == 1
    capsys.readouterr()
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{fine}:{files[0]}",
                 "--out", str(tmp_path / "fine.ckpt")]) == 0
    # the pre-training stage also trained on the other fold's file, whose training split is this fold's test
    cfg["stages"][0]["train"]["extra_data"] = [str(files[1])]
    cfg_path.write_text(json.dumps(cfg))
    capsys.readouterr()
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{fine}:{files[0]}",
                 "--out", str(tmp_path / "leak.ckpt")]) == 2
    assert "not held out" in capsys.readouterr().err
    del cfg["stages"]
    cfg_path.write_text(json.dumps(cfg))
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{fine}:{files[0]}",
                 "--out", str(tmp_path / "gone.ckpt")]) == 2
    assert "cannot be checked" in capsys.readouterr().err
    # an --init-from checkpoint that is there but was copied out of its run folder (no config.json): what
    # it trained on cannot be checked either (it was taken as having trained on nothing); and a run that
    # recorded its pre-training as unknown (gstcn train does, for such a checkpoint) is refused the same way
    copied = d / "copied.ckpt"
    copied.write_bytes(ckpts[1].read_bytes())
    cfg["train"]["init_from"] = str(copied)
    cfg_path.write_text(json.dumps(cfg))
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{fine}:{files[0]}",
                 "--out", str(tmp_path / "copied.ckpt")]) == 2
    assert "copied.ckpt (--init-from), which has no config.json" in capsys.readouterr().err
    cfg["stages"] = [{"init_from": str(copied), "trained_on": "unknown"}, {"data": own, "init_from": str(copied)}]
    cfg_path.write_text(json.dumps(cfg))
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{fine}:{files[0]}",
                 "--out", str(tmp_path / "unknown.ckpt")]) == 2
    assert "a checkpoint without its run's config" in capsys.readouterr().err
    # the same pair twice, and --split with --held-out, are refused
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{ckpts[0]}:{files[0]}",
                 f"{ckpts[0]}:{files[0]}", "--out", str(tmp_path / "twice.ckpt")]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["calibrate", "--checkpoint", str(ckpts[0]), "--held-out", f"{ckpts[0]}:{files[0]}",
                 "--split", "test", "--out", str(tmp_path / "split.ckpt")]) == 2
    assert "--split and --folds" in capsys.readouterr().err


def test_a_fold_file_as_extra_data_is_refused_unless_its_training_split_alone(folds, tiny_data, tmp_path, capsys):
    """--extra-data adds every split of an extra file: a fold file's test fold would be trained on, so such a
    file is refused by name (with the way out), and its training split kept alone (scripts/keep_split.py) is
    taken."""
    import importlib.util
    from pathlib import Path

    from gstcn.cli import main
    from gstcn.data.scenes import SceneDataset

    d, files, _ = folds
    capsys.readouterr()
    assert main(["train", "--data", str(files[0]), "--extra-data", str(files[1]), "--run", str(tmp_path / "r"),
                 "--epochs", "1", "--batch-size", "16"]) == 2
    err = capsys.readouterr().err
    assert str(files[1]) in err and "keep_split.py" in err and not (tmp_path / "r" / "config.json").exists()
    spec = importlib.util.spec_from_file_location("keep_split", Path(__file__).resolve().parents[1] / "scripts"
                                                  / "keep_split.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    alone = tmp_path / "f1-train.npz"
    assert script.main([str(files[1]), "--split", "train", "--out", str(alone)]) == 0
    # (another recording as --data: one recording cannot be in both; the synthetic ids are unrelated)
    assert main(["train", "--data", str(tiny_data[1]), "--extra-data", str(alone), "--keep-shared-ids", str(alone),
                 "--run", str(tmp_path / "r2"), "--epochs", "1", "--batch-size", "16"]) == 0
    added = json.loads((tmp_path / "r2" / "config.json").read_text())["extra_data_added"][str(alone)]["added"]
    assert added == int((SceneDataset.load(files[1]).split == 0).sum())
