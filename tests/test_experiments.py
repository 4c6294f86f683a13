"""The paper's experiments: robustness cases exactly as specified, and every experiment end to end on tiny
data (quick preset with one epoch)."""
from __future__ import annotations

import json
from dataclasses import asdict, replace

import numpy as np
import pytest

from gstcn.cli import main
from gstcn.data.batching import collate_scenes
from gstcn.experiments.corruption import CaseOne, CaseTwo, Entering, SameVehiclesAsCaseTwo
from gstcn.experiments.suite import EXPERIMENTS


def test_case_one_removes_the_exact_fraction_and_interpolates_only_there(tiny_data):
    _, _, ds = tiny_data
    test = ds.indices("test")
    c = CaseOne(ds.sc_n, test, seed=3)
    total = int(ds.sc_n[test].sum())
    assert c.total_sequences == total and len(c.selected) == round(0.5 * total)
    g = ds.gather(test)
    out = c(g)
    changed = ~np.isclose(out["hist"], g["hist"], atol=0, rtol=0, equal_nan=True).all(-1)  # [B, N, T]
    for b, s in enumerate(g["scene"].tolist()):
        for n in range(int(g["veh_mask"][b].sum())):
            k = int(changed[b, n].sum())
            if (s, n) in c.selected:
                obs = int(g["hist_mask"][b, n].sum())
                assert k == min(round(0.2 * obs), obs - 2)  # exactly 20% of its points (3 of 16)
                assert not changed[b, n, -1] and not changed[b, n, 0]  # t0 and the first point stay
            else:
                assert k == 0
    assert c.removed_points == int(changed.sum())
    # the filled points are cubic Hermite interpolations: close to the smooth truth they replace
    err = np.abs(out["hist"] - g["hist"])[changed]
    assert err.max() < 0.5
    # the same choices whatever the batching
    c2 = CaseOne(ds.sc_n, test, seed=3)
    half = len(test) // 2
    parts = [c2(ds.gather(test[:half]))["hist"], c2(ds.gather(test[half:]))["hist"]]
    n = out["hist"].shape[1]
    for p, sl in zip(parts, (slice(0, half), slice(half, None))):
        assert np.allclose(p, out["hist"][sl, :p.shape[1]], equal_nan=True)
        assert np.isnan(out["hist"][sl, p.shape[1]:n]).all()


def test_entering_cuts_histories_to_their_last_points_whatever_the_batching(tiny_data):
    """--entering P: a chosen vehicle keeps its last 1..T-1 history points (the rest unobserved, NaN), never
    the centre one, never a vehicle already partly observed; futures untouched; the same cuts whatever the
    batching; P = 0 changes nothing and P = 1 cuts every candidate."""
    _, _, ds = tiny_data
    test = ds.indices("test")
    g = ds.gather(test)
    out = Entering(1.0, seed=2)(g)
    cut = (out["hist_mask"] != g["hist_mask"]).any(-1)
    cand = g["hist_mask"].all(-1) & g["veh_mask"]
    cand[np.arange(len(test)), g["centre"]] = False
    assert cand.any() and (cut == cand).all()  # P = 1: exactly the candidates
    kept = out["hist_mask"][cut]
    assert kept[:, -1].all() and (kept.sum(-1) < kept.shape[-1]).all()
    assert (np.diff(kept.astype(int), axis=-1) >= 0).all()  # what goes is the start of the history
    assert np.isnan(out["hist"][cut][~kept]).all() and np.array_equal(out["fut"], g["fut"], equal_nan=True)
    assert np.array_equal(Entering(0.0)(g)["hist_mask"], g["hist_mask"])
    some = Entering(0.5, seed=2)
    whole = some(ds.gather(test))["hist_mask"]
    half = len(test) // 2
    parts = [Entering(0.5, seed=2)(ds.gather(t))["hist_mask"] for t in (test[:half], test[half:])]
    for part, sl in zip(parts, (slice(0, half), slice(half, None))):
        assert np.array_equal(part, whole[sl, :part.shape[1]])
    assert 0 < some.cut < int(cand.sum())
    with pytest.raises(ValueError, match="probability"):
        Entering(1.5)


def test_case_two_removes_one_non_centre_vehicle_per_scene(tiny_data):
    _, _, ds = tiny_data
    test = ds.indices("test")[:20]
    c = CaseTwo(seed=0)
    b0 = collate_scenes(ds, test)
    b = collate_scenes(ds, test, c)
    n0, n1 = b0.veh_mask.sum(1), b.veh_mask.sum(1)
    multi = n0 >= 2
    assert (n1[multi] == n0[multi] - 1).all() and (n1[~multi] == n0[~multi]).all()
    for i in range(len(test)):  # the centre vehicle is kept and still the centre
        assert b.track[i, b.centre[i]] == b0.track[i, b0.centre[i]]
        kept = set(b.track[i][b.veh_mask[i]].tolist())
        assert kept == set(b0.track[i][b0.veh_mask[i]].tolist()) - {c.removed.get(int(test[i]), -5)}
    # the others keep their order and their data, closed up; the removed one is padding
    g0 = ds.gather(test)
    g = c(g0)
    for i, s in enumerate(test.tolist()):
        n = int(g0["veh_mask"][i].sum())
        kept = [j for j in range(n) if g0["track"][i, j] != c.removed.get(s, -5)]
        for k in ("hist", "fut", "hist_mask", "fut_mask", "track"):
            np.testing.assert_array_equal(g[k][i, :len(kept)], g0[k][i, kept])
        assert g["centre"][i] == kept.index(int(g0["centre"][i]))
        assert not g["veh_mask"][i, len(kept):].any() and (g["track"][i, len(kept):] == -1).all()
        assert np.isnan(g["hist"][i, len(kept):]).all()
    # the comparison set scores exactly the vehicles Case II keeps
    s = collate_scenes(ds, test, SameVehiclesAsCaseTwo(seed=0))
    assert int(s.fut_mask.any(-1).sum()) == int(b.fut_mask.any(-1).sum())


@pytest.fixture(scope="module")
def report(smallest_data, tmp_path_factory):
    _, npz, _ = smallest_data
    out = tmp_path_factory.mktemp("report")
    assert main(["experiment", "paper", "--data", str(npz), "--out", str(out), "--preset", "quick",
                 "--epochs", "1"]) == 0
    return out


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_experiment_writes_its_report(report, name):
    md = (report / f"{name}.md").read_text()
    assert md.startswith("## ")
    js = json.loads((report / f"{name}.json").read_text())
    if name in ("size-speed", "qualitative"):
        assert (report / f"{name}.md").stat().st_size > 200
        return
    assert (report / f"{name}.csv").exists()
    measured = js["measured"]
    assert measured
    if name == "calibration":  # coverage per horizon at every level of the reliability figure, every model
        assert {"GSTCN", "V-LSTM", "CS-LSTM", "CS-LSTM-M", "CV (Kalman)", "CV (last 2 points)"} <= set(measured)
        # CS-LSTM-M also scored as its six maneuvers' mixture (its own row: the most probable maneuver's)
        assert "CS-LSTM-M (mixture)" in measured and "CS-LSTM-M (mixture)" in md
        assert measured["CS-LSTM-M (mixture)"]["mean"]["nll"] != measured["CS-LSTM-M"]["mean"]["nll"]
        for modes in measured.values():
            cov = modes["mean"]["coverage"]
            assert {"0.68", "0.95"} <= set(cov) and all(0 <= v <= 1 for c in cov.values() for v in c)
            assert all(np.diff([cov[k][0] for k in sorted(cov, key=float)]) >= 0)  # wider ellipses hold more
        assert "| 68% |" in md and (report / "calibration.png").stat().st_size > 5000
        return
    for modes in measured.values():
        m = modes["mean"]
        assert len(m["rmse"]) == 5 and all(np.isfinite(m["rmse"]))
        assert m["scenes"] > 0 and m["points_at_horizon"] > 0
    if js["quoted"]:
        assert "(paper, quoted)" in md


def test_paper_report_index_config_and_reuse(report, smallest_data, tiny_data, capsys):
    idx = (report / "index.md").read_text()
    for name in EXPERIMENTS:
        assert (report / f"{name}.md").read_text().splitlines()[0] in idx
    cfg = json.loads((report / "config.json").read_text())
    assert cfg["preset"]["name"] == "quick" and cfg["preset"]["train"]["epochs"] == 1
    assert cfg["data_summary"]["scenes"] > cfg["test_scenes"] > 0
    one = json.loads((report / "one-vehicle.json").read_text())["measured"]
    assert one["GSTCN-ONE"]["mean"]["seeds"] == 2  # main models repeated over the preset's seeds
    assert one["GSTCN-ONE"]["mean"]["std"] is not None
    sp = json.loads((report / "size-speed.json").read_text())
    assert {r["vehicles"] for r in sp["rows"]} == {120}
    for png in ("layers.png", "location.png", "qualitative-mild.png", "qualitative-congested.png"):
        assert (report / png).stat().st_size > 5000
    # a second run reuses every trained model instead of training again
    runs = sorted(p.name for p in (report / "runs").iterdir())
    stamp = {p: (report / "runs" / p / "done.json").stat().st_mtime for p in runs}
    _, npz, _ = smallest_data
    main(["experiment", "modules", "--data", str(npz), "--out", str(report), "--epochs", "1"])
    assert {p: (report / "runs" / p / "done.json").stat().st_mtime for p in runs} == stamp
    # other training settings do not silently reuse those runs: refused, naming the run and the setting
    capsys.readouterr()
    assert main(["experiment", "modules", "--data", str(npz), "--out", str(report), "--epochs", "2"]) == 2
    err = capsys.readouterr().err
    assert "trained with other settings" in err and "epochs 1 -> 2" in err
    assert {p: (report / "runs" / p / "done.json").stat().st_mtime for p in runs} == stamp
    # nor other data (the finished runs were reused and scored on its test scenes): refused before the report's
    # config.json is rewritten to name it
    config = (report / "config.json").read_text()
    _, tiny_npz, _ = tiny_data
    assert main(["experiment", "modules", "--data", str(tiny_npz), "--out", str(report), "--epochs", "1"]) == 2
    assert "other scenes than this experiment's data" in capsys.readouterr().err
    assert (report / "config.json").read_text() == config
    assert main(["experiment", "modules", "--data", str(npz), "--out", str(report), "--epochs", "0"]) == 2
    assert "--epochs 0: a count of at least 1" in capsys.readouterr().err
    done = report / "runs" / "gstcn-s0" / "done.json"
    kept = done.read_text()
    done.write_text(kept[:9])  # a marker cut short names itself
    assert main(["experiment", "modules", "--data", str(npz), "--out", str(report), "--epochs", "1"]) == 2
    assert f"{done}: unreadable" in capsys.readouterr().err
    done.write_text(kept)


def test_a_report_refuses_another_source_and_resumes_a_run_stopped_between_its_checkpoints(smallest_data, tiny_data,
                                                                                          tmp_path):
    """A source --data is prepared into the report folder once: another source there is refused, not scored
    with the first's models. A run stopped while its checkpoint was being replaced holds only previous.ckpt: it
    is resumed, not refused as a run the caller did not ask to resume."""
    import shutil

    from gstcn.errors import ConfigError
    from gstcn.experiments.runner import Runner

    raw, npz, _ = tiny_data
    shutil.copyfile(npz, tmp_path / "data.npz")  # as a first call with --data RAW left it
    (tmp_path / "config.json").write_text(json.dumps({"data_resolved": str(raw.resolve())}))
    Runner(raw, tmp_path, preset="quick", epochs=1)
    other, _, _ = smallest_data
    with pytest.raises(ConfigError, match=r"data\.npz was prepared from .*tiny\.txt, not --data .*"):
        Runner(other, tmp_path, preset="quick", epochs=1)
    Runner(npz, tmp_path / "r", preset="quick", epochs=1).model("gstcn", 0)
    run = tmp_path / "r" / "runs" / "gstcn-s0"
    (run / "done.json").unlink()
    (run / "checkpoints" / "last.ckpt").rename(run / "checkpoints" / "previous.ckpt")
    Runner(npz, tmp_path / "r", preset="quick", epochs=1).model("gstcn", 0)
    assert (run / "checkpoints" / json.loads((run / "done.json").read_text())["best"]).exists()


def test_a_presets_model_options_apply_unless_a_flag_says_otherwise(tmp_path):
    """--preset recipe brings the recipe's model options, to GSTCN and the baselines; a flag wins; a report folder's
    run trained with other model options is refused by name."""
    from gstcn.cli import build_parser
    from gstcn.cli.model import model_config
    from gstcn.errors import ConfigError
    from gstcn.experiments.runner import _same_training
    from gstcn.training.train import PRESETS, TrainConfig

    def cfg(*extra):
        return model_config(build_parser().parse_args(["train", "--data", "d.npz", "--run", "r", *extra]))

    recipe = cfg("--preset", "recipe")
    assert recipe.observed_input and recipe.base_velocity == "own-or-neighbours" and recipe.dropout == 0.0
    assert recipe.distribution == "student-t" and cfg().distribution == "gaussian"
    assert cfg("--preset", "recipe", "--distribution", "gaussian").distribution == "gaussian"
    assert cfg("--preset", "recipe", "--dropout", "0.5").dropout == 0.5 and cfg().dropout == 0.5
    r = PRESETS["recipe"]
    assert r.truncate == 0.1 and r.speed_scale == 0.2 and r.mirror == 0.5
    assert not cfg("--preset", "recipe", "--no-observed-input").observed_input
    assert cfg("--preset", "recipe", "--base-velocity", "own").base_velocity == "own"
    plain = cfg()
    assert not plain.observed_input and plain.base_velocity == "own"
    for arch in ("vlstm", "cslstm", "cslstm-m"):  # the baselines get the same recipe
        base = cfg("--preset", "recipe", "--model", arch)
        assert base.observed_input and base.base_velocity == "own-or-neighbours" and base.distribution == "student-t"
        assert not cfg("--model", arch).observed_input

    # the recipe without the per-vehicle rows it was chosen with gets a note on stderr, nothing else does
    from gstcn.cli.model import recipe_warning

    def note(*extra):
        a = build_parser().parse_args(["train", "--data", "d.npz", "--run", "r", *extra])
        return recipe_warning(a.preset, a.extra_data)

    assert "--extra-data" in note("--preset", "recipe")
    assert note("--preset", "recipe", "--extra-data", "p.npz") is None
    assert note() is None and note("--preset", "quick") is None

    run = tmp_path / "gstcn-s0"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": asdict(TrainConfig()), "model": asdict(plain)}))
    _same_training(run, TrainConfig(), plain)  # the same: reused
    with pytest.raises(ConfigError, match="base_velocity 'own' -> 'own-or-neighbours'"):
        _same_training(run, TrainConfig(), recipe)
    # a config written before a setting existed was trained with its default: reused where that default is
    # wanted, refused where the new value is
    old_train = {k: v for k, v in asdict(TrainConfig()).items() if k != "truncate"}
    old_model = {k: v for k, v in asdict(plain).items() if k not in ("observed_input", "base_velocity")}
    (run / "config.json").write_text(json.dumps({"train": old_train, "model": old_model}))
    _same_training(run, TrainConfig(), plain)
    with pytest.raises(ConfigError, match="truncate 0.0 -> 0.1"):
        _same_training(run, replace(TrainConfig(), truncate=0.1), plain)
    with pytest.raises(ConfigError, match="observed_input False -> True"):
        _same_training(run, TrainConfig(), recipe)
    # a scene spec other than the default: the run's saved model config holds its lengths, and so does the
    # one the runner asks for (made with the data's spec), so a finished run is reused
    from gstcn.models.registry import make_config
    from gstcn.spec import SceneSpec

    short = make_config("gstcn", SceneSpec(hist_steps=11))
    (run / "config.json").write_text(json.dumps({"train": asdict(TrainConfig()), "model": asdict(short)}))
    _same_training(run, TrainConfig(), short)
    with pytest.raises(ConfigError, match="hist_steps 11 -> 16"):
        _same_training(run, TrainConfig(), plain)


def test_a_report_with_extra_data_reuses_its_runs(smallest_data, tmp_path):
    """A run trained with --extra-data records the joined scenes' summary (its resume compares those) and its
    --data's alone, which the report compares with its own --data: a second call reuses the run (it was
    refused as other scenes than the experiment's, the joined summary being compared)."""
    from conftest import weaving_tracks
    from gstcn.data.ngsim import write_ngsim
    from gstcn.data.prepare import prepare
    from gstcn.data.scenes import SplitConfig
    from gstcn.experiments.runner import Runner

    _, npz, _ = smallest_data
    extra = weaving_tracks(seconds=14.0, seed=2)
    extra["vehicle_id"] += 1000  # other vehicles (extra scenes sharing an id with a val / test one are dropped)
    write_ngsim(extra, tmp_path / "extra.txt", layout="txt")
    prepare([tmp_path / "extra.txt"], tmp_path / "extra.npz", split_cfg=SplitConfig(method="random", seed=0))
    Runner(npz, tmp_path / "r", preset="quick", epochs=1, extra_data=[tmp_path / "extra.npz"]).model("gstcn", 0)
    done = tmp_path / "r" / "runs" / "gstcn-s0" / "done.json"
    stamp = done.stat().st_mtime_ns
    cfg = json.loads((done.parent / "config.json").read_text())
    assert cfg["main_data_summary"]["scenes"] < cfg["data_summary"]["scenes"]
    Runner(npz, tmp_path / "r", preset="quick", epochs=1, extra_data=[tmp_path / "extra.npz"]).model("gstcn", 0)
    assert done.stat().st_mtime_ns == stamp


def test_a_runs_extra_data_compares_resolved_whichever_way_it_was_recorded(tmp_path, monkeypatch):
    """Runs record --extra-data resolved since 2026-12-25, as typed before: the same file either way is the
    same setting (a report of older runs is not refused for it), another file is not."""
    from dataclasses import asdict, replace

    from gstcn.errors import ConfigError
    from gstcn.experiments.runner import _same_training
    from gstcn.training.train import TrainConfig

    run = tmp_path / "run"
    run.mkdir()
    old = replace(TrainConfig(), extra_data=("extra.npz",))
    (run / "config.json").write_text(json.dumps({"train": asdict(old)}))
    monkeypatch.chdir(tmp_path)
    _same_training(run, replace(old, extra_data=(str(tmp_path / "extra.npz"),)))
    with pytest.raises(ConfigError, match="extra_data"):
        _same_training(run, replace(old, extra_data=(str(tmp_path / "other.npz"),)))
