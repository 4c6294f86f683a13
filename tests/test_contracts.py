"""The contracts every part relies on: the scene spec travels from `prepare` through training into every
checkpoint and exported file and is read back everywhere; inference needs no training stack; no import
cycles inside the package."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from conftest import weaving_tracks
from gstcn.cli import main
from gstcn.data.ngsim import write_ngsim
from gstcn.data.scenes import SceneDataset
from gstcn.spec import SceneSpec, spec_of

SRC = Path(__file__).resolve().parents[1] / "src" / "gstcn"


@pytest.fixture(scope="module")
def short_spec_run(tmp_path_factory):
    """`gstcn prepare --history 2 --future 4` on 40 s of synthetic traffic, then one epoch of training."""
    d = tmp_path_factory.mktemp("spec")
    raw = d / "traffic.txt"
    write_ngsim(weaving_tracks(seconds=40.0), raw, layout="txt")
    assert main(["prepare", str(raw), "--out", str(d / "s.npz"), "--history", "2", "--future", "4",
                 "--split", "random"]) == 0
    assert main(["train", "--data", str(d / "s.npz"), "--run", str(d / "run"), "--epochs", "1", "--patience", "0",
                 "--batch-size", "16"]) == 0
    return d, raw, d / "s.npz", d / "run" / "checkpoints" / "best.ckpt"


SHORT = SceneSpec(hz=5.0, hist_steps=11, fut_steps=20)


def test_prepare_writes_the_spec_and_training_stores_it(short_spec_run):
    d, _, npz, best = short_spec_run
    assert SceneDataset.load(npz).spec == SHORT
    assert SceneSpec.from_dict(json.loads((d / "run" / "config.json").read_text())["spec"]) == SHORT
    ck = torch.load(best, weights_only=True)
    assert SceneSpec.from_dict(ck["hyper_parameters"]["spec"]) == SHORT
    from gstcn.models.checkpoint import load_model

    m = load_model(best)
    assert m.spec == SHORT and (m.cfg.hist_steps, m.cfg.fut_steps) == (11, 20)
    # the validation loop logged the field's metric per horizon of this spec, not only the loss
    log = pd.read_csv(next((d / "run" / "logs").glob("version_*/metrics.csv")))
    assert {"val_rmse_1s", "val_rmse_4s", "val_rmse_avg", "val_ade", "val_fde"} <= set(log.columns)
    assert "val_rmse_5s" not in log.columns and np.isfinite(log["val_rmse_avg"].dropna()).all()


def test_evaluate_and_predict_follow_the_spec(short_spec_run, capsys):
    d, _, npz, best = short_spec_run
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(npz), "--out", str(d / "ev")]) == 0
    rep = json.loads((d / "ev.json").read_text())
    for name in ("GSTCN", "CV (Kalman)"):
        assert rep["results"][name]["mean"]["horizons_s"] == [1.0, 2.0, 3.0, 4.0]
    cols = pd.read_csv(d / "ev.csv").columns
    assert "rmse_4s" in cols and "rmse_5s" not in cols
    assert main(["predict", "--checkpoint", str(best), "--data", str(npz), "--out", str(d / "p.csv")]) == 0
    p = pd.read_csv(d / "p.csv")
    assert p["step"].max() == 20 and (p.groupby(["scene", "vehicle_id"]).size() == 20).all()
    assert (p["frame"] - p["t0_frame"]).max() == 40  # 4 s of 10 Hz frames
    # the report says how best-of-K sampled, has every untrained baseline, calibration and the reliability figure
    assert rep["sampler"] == "trajectory" and {"CV (Kalman)", "CV (last 2 points)"} <= set(rep["results"])
    cal = pd.read_csv(d / "ev-calibration.csv")
    assert set(cal["nominal"]) == {"68%", "95%"} and "inside_4s" in cal.columns
    assert (d / "ev-reliability.png").stat().st_size > 10_000
    assert "best_of_5 (trajectory samples)" in set(pd.read_csv(d / "ev.csv")["prediction"])
    assert "best-of-5: per vehicle the sampled trajectory with the lowest ADE" in capsys.readouterr().out
    # an --out naming no format is refused before anything is read or predicted (the data here is missing)
    assert main(["predict", "--checkpoint", str(best), "--data", str(d / "missing.npz"), "--out",
                 str(d / "p.txt")]) == 2
    assert "p.txt: use a .csv or .parquet file name" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(npz), "--samples", "0", "--no-cv",
                 "--out", str(d / "ev0")]) == 0
    assert "means only (--samples 0: no best-of-K)" in capsys.readouterr().out
    assert set(pd.read_csv(d / "ev0.csv")["prediction"]) == {"mean"}
    # --split all is refused on a file the checkpoint's run trained on (its config.json names it) ...
    for cmd, out in (("evaluate", d / "evall"), ("predict", d / "pall.csv")):
        assert main([cmd, "--checkpoint", str(best), "--data", str(npz), "--split", "all", "--out", str(out)]) == 2
        assert f"of the windows of {npz} (through {npz})" in capsys.readouterr().err
    # ... and on a file of the same traffic prepared again (the run's training windows under another name) ...
    again = d / "again.npz"
    assert main(["prepare", str(d / "traffic.txt"), "--out", str(again), "--history", "2", "--future", "4",
                 "--block", "10"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(again), "--split", "all", "--samples", "0",
                 "--no-cv", "--out", str(d / "evagain")]) == 2
    assert f"of the windows of {again} (through {npz})" in capsys.readouterr().err
    # ... and on other traffic scores every scene, those left out at time-block boundaries (split -1) too
    write_ngsim(weaving_tracks(seconds=40.0, seed=1), d / "other-traffic.txt", layout="txt")
    timed = d / "timed.npz"
    assert main(["prepare", str(d / "other-traffic.txt"), "--out", str(timed), "--history", "2", "--future", "4",
                 "--block", "10"]) == 0
    ds = SceneDataset.load(timed)
    assert (ds.split == -1).any()
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(timed), "--samples", "0", "--no-cv",
                 "--split", "all", "--out", str(d / "evall")]) == 0
    assert "--split all: every scene of" in capsys.readouterr().err
    rep_all = json.loads((d / "evall.json").read_text())
    assert rep_all["split"] == "all" and rep_all["scenes"] == len(ds) > len(ds.indices(None))
    assert main(["predict", "--checkpoint", str(best), "--data", str(timed), "--split", "all",
                 "--out", str(d / "pall.csv")]) == 0
    assert pd.read_csv(d / "pall.csv")["scene"].nunique() == len(ds)
    # a vehicle-split file: with --split all every member's future is ground truth, not only its own split's
    from argparse import Namespace

    from gstcn.cli.model import scoring_checks

    by_vehicle = d / "by-vehicle.npz"
    assert main(["prepare", str(d / "other-traffic.txt"), "--out", str(by_vehicle), "--history", "2", "--future",
                 "4", "--split", "vehicle"]) == 0
    vs = SceneDataset.load(by_vehicle)
    assert vs.trk_split is not None
    before = vs.gather(np.arange(len(vs)))["fut_mask"].sum()
    after = scoring_checks(vs, Namespace(data=str(by_vehicle), split="all", checkpoint=[str(best)]))
    assert after.gather(np.arange(len(vs)))["fut_mask"].sum() > before
    # a run config that is not JSON is named, not a bare decoding error
    import shutil

    broken = d / "broken-run"
    (broken / "checkpoints").mkdir(parents=True)
    shutil.copy(best, broken / "checkpoints" / "best.ckpt")
    (broken / "config.json").write_text("{cut short")
    assert main(["evaluate", "--checkpoint", str(broken / "checkpoints" / "best.ckpt"), "--data", str(timed),
                 "--split", "all", "--samples", "0", "--no-cv", "--out", str(d / "evb")]) == 2
    assert f"{broken / 'config.json'}: the run config of" in capsys.readouterr().err
    # and so it is where a fine-tuning run reads its pre-training run's stages from it (the same reader)
    assert main(["train", "--data", str(timed), "--init-from", str(broken / "checkpoints" / "best.ckpt"),
                 "--epochs", "1", "--run", str(d / "ft-broken")]) == 2
    assert f"{broken / 'config.json'}: the run config of" in capsys.readouterr().err
    # K sampled trajectories next to the means, in the source's coordinates
    assert main(["predict", "--checkpoint", str(best), "--data", str(npz), "--out", str(d / "ps.csv"),
                 "--samples", "3", "--seed", "1"]) == 0
    ps = pd.read_csv(d / "ps.csv")
    assert sorted(ps["sample"].unique()) == [0, 1, 2, 3]
    key = ["scene", "vehicle_id", "step"]
    means = ps[ps["sample"] == 0].sort_values(key).reset_index(drop=True)
    ref = p.sort_values(key).reset_index(drop=True)
    mx, my = [c for c in p.columns if c.startswith("mu_")]  # the source's axes (here NGSIM Local_X / Local_Y)
    np.testing.assert_allclose(means[[mx, my]], ref[[mx, my]], atol=1e-9)
    s1 = ps[ps["sample"] == 1].sort_values(key).reset_index(drop=True)
    cov = [c for c in p.columns if c.startswith("cov_")]
    assert s1[cov].isna().all().all() and not np.allclose(s1[mx], ref[mx])
    # whole-trajectory samples: each vehicle's deviation from its mean keeps one sign along the future
    dev = np.sign(s1[my] - ref[my]).groupby([s1["scene"], s1["vehicle_id"]]).nunique()
    assert (dev == 1).mean() > 0.9


def test_replay_export_and_online_follow_the_spec(short_spec_run, capsys):
    from gstcn.deploy.export import OnnxPredictor, load_torchscript
    from gstcn.deploy.online import OnlinePredictor
    from gstcn.models.checkpoint import load_model

    d, raw, _, best = short_spec_run
    capsys.readouterr()
    assert main(["replay", str(raw), "--checkpoint", str(best), "--seconds", "5"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["rmse_m"]) == {"1s", "3s"} and res["error_points"] > 0
    assert main(["export", "--checkpoint", str(best), "--out", str(d / "m.onnx")]) == 0
    assert main(["export", "--checkpoint", str(best), "--format", "torchscript", "--out", str(d / "m.pt")]) == 0
    assert "11 history / 20 future points at 5 Hz" in capsys.readouterr().out
    model = load_model(best)
    onnx_model, ts_model = OnnxPredictor(d / "m.onnx"), load_torchscript(d / "m.pt")
    assert onnx_model.spec == ts_model.spec == SHORT
    outs = []
    for m in (model, onnx_model, ts_model):
        pred = OnlinePredictor(m)
        assert pred.spec == SHORT
        for k in range(11):
            t = k * 0.2
            out = pred.update(t, [1, 2, 3], [(20 * t, 1.8), (30 + 22 * t, 5.5), (-20 + 25 * t, 1.9)])
        assert out.mean.shape == (3, 20, 2) and out.observed.shape == (3, 11) and out.observed.all()
        outs.append(out.mean)
    assert np.abs(outs[1] - outs[0]).max() < 1e-4 and np.abs(outs[2] - outs[0]).max() < 1e-4
    capsys.readouterr()
    assert main(["bench", "infer", "--checkpoint", str(best), "--vehicles", "5", "--batch", "1", "--repeats", "1",
                 "--warmup", "0", "--backends", "eager", "--baselines", "cv"]) == 0
    assert "| CV (Kalman) eager | 5 | 1 |" in capsys.readouterr().out


def test_a_model_refuses_scenes_of_another_spec(short_spec_run, tiny_data):
    from gstcn.models.checkpoint import load_model
    from gstcn.predict import predict_arrays, predict_dataset

    _, _, _, best = short_spec_run
    m = load_model(best)
    _, _, default_ds = tiny_data
    with pytest.raises(ValueError, match="11 history / 20 future points at 5 Hz"):
        predict_dataset(m, default_ds)
    with pytest.raises(ValueError, match="the model reads 11"):
        predict_arrays(m, np.zeros((2, 16, 2)))
    from gstcn.evaluation.evaluate import evaluate_all

    with pytest.raises(ValueError, match="11 history / 20 future points at 5 Hz"):
        evaluate_all({"short": m}, default_ds, "test", k=0)
    _, tiny_npz, _ = tiny_data
    with pytest.raises(ValueError, match=f"{tiny_npz}: the model was trained on scenes of 11"):  # names the file
        evaluate_all({"short": m}, SceneDataset.load(tiny_npz), "test", k=0)


def test_evaluate_options_are_checked_before_the_work_and_its_files_named_from_out(short_spec_run, capsys):
    """Options out of range, or given without the option they set (ignored before), and an --out that cannot
    be written (found after the whole evaluation before) are refused first; a dot in --out's name is not a
    suffix (model.s0 and model.s1 wrote one model.json), r.json names r-calibration.csv, and a report written
    again has no file of the earlier one (its --bootstrap intervals read as this one's); a model scored on
    scenes of other neighbourhoods than it learned from is warned about, naming the file."""
    d, raw, npz, best = short_spec_run
    ev = ["evaluate", "--checkpoint", str(best), "--data", str(npz), "--no-cv"]
    capsys.readouterr()
    for extra, said in ((["--samples", "-1"], "--samples -1: K for best-of-K"),
                        (["--bootstrap", "1"], "--bootstrap 1: one resample gives no interval"),
                        (["--bootstrap", "5", "--bootstrap-block", "inf"], "--bootstrap-block inf: a positive"),
                        (["--bootstrap-block", "30"], "--bootstrap-block sets the blocks of --bootstrap R"),
                        (["--adapt-window", "10"], "--adapt-window: settings of --adapt-spread"),
                        (["--adapt-spread", "--adapt-refit-every", "-1"], "--adapt-refit-every -1: a count"),
                        (["--out", str(d / "a-file" / "sub" / "r")], "cannot make its folder")):
        if extra[-1].endswith("r"):
            (d / "a-file").write_text("")
        assert main(ev + extra) == 2, extra
        assert said in capsys.readouterr().err, extra
    for name in ("model.s0", "model.s1"):
        assert main(ev + ["--samples", "0", "--out", str(d / "dots" / name)]) == 0
    assert {p.name for p in (d / "dots").glob("*.json")} == {"model.s0.json", "model.s1.json"}
    assert main(ev + ["--samples", "0", "--bootstrap", "20", "--out", str(d / "dots" / "r.json")]) == 0
    assert (d / "dots" / "r-calibration.csv").exists() and (d / "dots" / "r-intervals.csv").exists()
    assert main(ev + ["--samples", "0", "--out", str(d / "dots" / "r")]) == 0
    assert (d / "dots" / "r.json").exists() and not (d / "dots" / "r-intervals.csv").exists()
    near = d / "near.npz"
    assert main(["prepare", str(raw), "--out", str(near), "--history", "2", "--future", "4", "--range", "30",
                 "--split", "random"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(near), "--no-cv", "--samples", "0"]) == 0
    assert f"warning: {near}: scenes cut with other neighbourhoods" in capsys.readouterr().err


def test_the_vehicle_order_is_part_of_the_spec(short_spec_run, capsys):
    """GSTCN's TDE reads neighbouring vehicle indices, so the canonical order a model was trained in is part
    of its scene contract: `prepare --order` writes it, training carries it into the checkpoint and the
    exported file, and data in another order is refused by name (evaluate, predict, joining extra data)."""
    from gstcn.deploy.export import OnnxPredictor
    from gstcn.models.checkpoint import load_model
    from gstcn.predict import predict_dataset

    d, raw, npz, best = short_spec_run
    assert SceneDataset.load(npz).spec.order == "lane" and load_model(best).spec.order == "lane"
    across = d / "longitudinal.npz"
    assert main(["prepare", str(raw), "--out", str(across), "--history", "2", "--future", "4", "--split", "random",
                 "--order", "longitudinal"]) == 0
    ds = SceneDataset.load(across)
    assert ds.spec == SceneSpec(hz=5.0, hist_steps=11, fut_steps=20, order="longitudinal")
    with pytest.raises(ValueError, match="trained on scenes with their vehicles in 'lane' order, this dataset has "
                                         "them in 'longitudinal' order"):
        predict_dataset(load_model(best), ds)
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(across), "--samples", "0", "--no-cv",
                 "--out", str(d / "ev-across")]) == 2
    assert "prepare the data with --order lane" in capsys.readouterr().err
    with pytest.raises(ValueError, match="different scene specs"):
        SceneDataset.load(npz).concat(ds, split="train")
    # as --extra-data, and to calibrate on: refused naming the file
    capsys.readouterr()
    assert main(["train", "--data", str(npz), "--extra-data", str(across), "--run", str(d / "run-mixed"),
                 "--epochs", "1"]) == 2
    assert f"{across}: --extra-data prepared with another scene spec than --data" in capsys.readouterr().err
    assert main(["train", "--data", str(across), "--run", str(d / "run-across"), "--epochs", "1", "--patience", "0",
                 "--batch-size", "16", "--mirror", "0.5"]) == 0
    trained = d / "run-across" / "checkpoints" / "best.ckpt"
    assert load_model(trained).spec.order == "longitudinal"
    assert main(["export", "--checkpoint", str(trained), "--out", str(d / "across.onnx")]) == 0
    assert OnnxPredictor(d / "across.onnx").spec.order == "longitudinal"
    assert len(predict_dataset(load_model(trained), ds)) > 0
    # a spec from before the order was recorded reads as the lane order, the only one prepared by default
    old = {k: v for k, v in SHORT.to_dict().items() if k != "order"}
    assert SceneSpec.from_dict(old).order == "lane"
    with pytest.raises(ValueError, match="unknown vehicle order 'diagonal'"):
        SceneSpec(order="diagonal")


def test_the_cv_filter_takes_its_horizon_and_step_from_the_spec():
    from gstcn.models.registry import build_model

    spec = SceneSpec(hz=10.0, hist_steps=21, fut_steps=30)
    cv = build_model("cv", spec=spec)
    t = torch.arange(21, dtype=torch.float64) * 0.1
    hist = torch.stack([25 * t, torch.zeros_like(t)], -1)[None, None]
    out = cv(hist, torch.ones(1, 1, 21, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool))
    assert out.shape == (1, 1, 30, 5)
    np.testing.assert_allclose(out[0, 0, :, 0], 25 * (2.0 + 0.1 * torch.arange(1, 31)), atol=0.05)
    assert spec_of(cv) == spec


def test_specs_are_validated():
    with pytest.raises(ValueError, match="at least 3 history points"):
        SceneSpec(hist_steps=2)
    with pytest.raises(ValueError, match="not the ones this version"):
        SceneSpec.from_dict({**SceneSpec().to_dict(), "frame": "something-else"})
    assert SceneSpec().horizons_s == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert SceneSpec(hz=10.0, fut_steps=25).horizons_s == [1.0, 2.0]
    assert SceneSpec.from_seconds(2, 4) == SHORT


def test_opening_a_checkpoint_and_predicting_online_import_no_training_stack(short_spec_run):
    _, _, _, best = short_spec_run
    code = ("import sys; from gstcn.models.checkpoint import load_model; from gstcn.deploy.online import "
            "OnlinePredictor; m = load_model(sys.argv[1]); p = OnlinePredictor(m); p.update(0.0, [1], [(0.0, 0.0)]); "
            "bad = [k for k in sys.modules if k.split('.')[0] in ('lightning', 'pytorch_lightning')]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code, str(best)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]


def _imports(path: Path) -> set[str]:
    """gstcn modules imported anywhere in a file (module level or inside functions)."""
    mod = ".".join(path.relative_to(SRC.parent).with_suffix("").parts)
    pkg = mod.rsplit(".", 1)[0] if path.name != "__init__.py" else mod.removesuffix(".__init__")
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n.startswith("gstcn")}
    return out


def test_the_package_has_no_import_cycles():
    files = {".".join(p.relative_to(SRC.parent).with_suffix("").parts).removesuffix(".__init__"): p
             for p in SRC.rglob("*.py")}
    graph = {m: {t for t in _imports(p) if t in files and t != m} for m, p in files.items()}
    # a package's __init__ listing its submodules is not a cycle with them
    graph = {m: {t for t in ts if not (m.startswith(t + ".") and files[t].name == "__init__.py")}
             for m, ts in graph.items()}
    state: dict = {}

    def visit(m, stack):
        state[m] = 1
        for t in graph[m]:
            if state.get(t) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t, stack + [t])
        state[m] = 2
    for m in graph:
        if m not in state:
            visit(m, [m])
