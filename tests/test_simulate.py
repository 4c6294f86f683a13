"""SUMO freeway simulation: realistic, deterministic, NGSIM-format, preparable."""
from __future__ import annotations

import hashlib

import pytest

pytest.importorskip("sumo", reason="the simulator is the optional extra gstcn[sim] (eclipse-sumo)")

from gstcn.cli import main
from gstcn.data.ngsim import read_ngsim
from gstcn.data.prepare import prepare, summarize
from gstcn.data.simulate import SimConfig, check_simulation, sim_config, simulate
from gstcn.errors import ConfigError


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("sim") / "sim.txt"
    simulate(p, SimConfig(minutes=1.0, warmup_minutes=1.5, seed=7))
    return p


def test_simulation_is_deterministic(sim_file, tmp_path):
    again = tmp_path / "again.txt"
    assert main(["simulate", "--minutes", "1", "--warmup", "1.5", "--seed", "7", "--out", str(again)]) == 0
    h = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()
    assert h(sim_file) == h(again)


def test_simulation_looks_like_a_freeway(sim_file):
    t = read_ngsim(sim_file)
    d = t.df
    assert t.report["layout"] == "txt"
    assert set(d["lane"].unique()) <= set(range(1, 7)) and d["lane"].nunique() == 6
    assert d["lon"].min() > -15 and d["lon"].max() < 650  # the 640 m study section
    for lane, g in d.groupby("lane"):  # 12 ft lanes, lane 1 leftmost
        assert abs(g["lat"].median() - (lane - 0.5) * 3.66) < 0.5
    # lane changes are smooth: lateral speed at 10 Hz stays below 2.5 m/s
    v = d.groupby("vehicle_id")["lat"].diff().abs().dropna() / 0.1
    assert v.max() < 2.5
    lc = (d.groupby("vehicle_id")["lane"].diff().fillna(0) != 0).sum()
    assert lc > 20


def test_the_us101_profile_is_slower_and_noisier_than_the_demo(sim_file, tmp_path, capsys):
    """`--profile us101` (the settings closer to NGSIM US-101): a lower speed limit, and white position noise
    on top of SUMO's exact positions, so 10 Hz lateral steps jitter where the demo's are smooth; the
    summary records every setting used; an unknown profile is refused by name."""
    import json as _json

    out = tmp_path / "us101.txt"
    assert main(["simulate", "--profile", "us101", "--minutes", "1", "--warmup", "1.5", "--seed", "7",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    info = _json.loads(printed[printed.index("{\n"):])  # the summary follows the progress bar
    assert info["config"]["road_speed"] == 17.0 and info["config"]["noise_lat"] == 0.03
    demo, us = read_ngsim(sim_file).df, read_ngsim(out).df
    speed = lambda d: (d.groupby("vehicle_id")["lon"].diff() / 0.1).dropna()
    assert speed(us).median() < 0.8 * speed(demo).median()
    # a lane keeper's lateral position: smooth in the demo, jittering by the noise (0.03 m per point) here
    jitter = lambda d: d.groupby("vehicle_id")["lat"].diff().diff().abs().median()
    assert jitter(demo) < 0.005 and 0.02 < jitter(us) < 0.1
    with pytest.raises(ValueError, match="unknown simulation profile 'i80'"):
        sim_config("i80")
    # --tracker-noise replaces the profile's noise (0 0: SUMO's exact positions, the quiet tracks of
    # docs/results/quiet-sim); a negative standard deviation is refused by name
    from gstcn.cli import build_parser
    from gstcn.cli.data import simulation_config

    parse = lambda *extra: build_parser().parse_args(["simulate", "--profile", "us101", "--out", "x.txt", *extra])
    quiet = simulation_config(parse("--tracker-noise", "0", "0"))
    assert (quiet.noise_lon, quiet.noise_lat, quiet.road_speed) == (0.0, 0.0, 17.0)
    assert (simulation_config(parse()).noise_lon, simulation_config(parse()).noise_lat) == (0.06, 0.03)
    with pytest.raises(ConfigError, match=r"--tracker-noise \(across\) -0.5: a standard deviation"):
        check_simulation(simulation_config(parse("--tracker-noise", "0.1", "-0.5")), tmp_path / "x.txt")


def test_simulation_settings_and_out_are_checked_before_sumo_runs(tmp_path, capsys):
    """Values SUMO fails on (in its own words, after the run, or not naming the option) or silently reads
    (a NaN noise written as no noise, an infinite one as empty fields) are refused first, naming the flag; so
    are an --out that is a folder (found after the run, leaving its temporary) or not a .txt name (the file
    prepare would then refuse by its suffix). A simulation shorter than one scene of the default spec is
    warned about (prepare would find none of those; a shorter --history / --future may still find some)."""
    (tmp_path / "folder.txt").mkdir()
    for extra, said in ((["--tracker-noise", "nan", "nan"], "--tracker-noise (along) nan"),
                        (["--tracker-noise", "inf", "0"], "--tracker-noise (along) inf"),
                        (["--lane-wander", "nan"], "--lane-wander nan"),
                        (["--minutes", "nan"], "--minutes nan: more than 0"),
                        (["--warmup", "-1"], "--warmup -1.0: at least 0"),
                        (["--seed", "-1"], "--seed -1: SUMO takes 0 .. 2147483647"),
                        (["--seed", "3000000000"], "--seed 3000000000"),
                        (["--out", str(tmp_path / "folder.txt")], "folder.txt: a folder"),
                        (["--out", str(tmp_path / "sim.npz")], "sim.npz: the simulation is written as an NGSIM text")):
        args = ["simulate", "--profile", "us101", "--out", str(tmp_path / "sim.txt"), *extra]
        assert main(args) == 2, extra
        assert said in capsys.readouterr().err, extra
    assert not list(tmp_path.glob("*.tmp"))
    short = check_simulation(SimConfig(minutes=0.1), tmp_path / "sim.txt")
    assert len(short) == 1 and "6 s of traffic, shorter than one scene of the default spec (3 s of history" in short[0]
    assert check_simulation(SimConfig(minutes=8 / 60), tmp_path / "sim.txt") == []


def test_lane_wander_moves_quiet_lane_keepers_sideways(tmp_path):
    """Without tracker noise, SUMO's lane keepers sit exactly on the lane centre (no lateral motion at all,
    which taught a model trained on it ellipses with no width across the road: docs/results/quiet-sim);
    --lane-wander (SL2015's lcSigma) lets them drift within the lane by centimetres, as MONA's do."""
    pytest.importorskip("sumo")
    from gstcn.cli import build_parser
    from gstcn.cli.data import simulation_config

    def lateral_steps(*extra):
        out = tmp_path / f"sim{len(extra)}.txt"
        assert main(["simulate", "--profile", "us101", "--tracker-noise", "0", "0", "--minutes", "1",
                     "--warmup", "1.5", "--seed", "3", *extra, "--out", str(out)]) == 0
        d = read_ngsim(out).df
        d = d[d.groupby("vehicle_id")["lane"].transform("nunique") == 1]  # vehicles that kept their lane
        return d.groupby("vehicle_id")["lat"].diff(10).abs().dropna()  # lateral change over 1 s (10 Hz)

    exact, wander = lateral_steps(), lateral_steps("--lane-wander", "0.35")
    assert exact.quantile(0.68) == 0.0  # most lane-keeping points do not move sideways at all
    assert 0.01 < wander.median() < 0.3 and wander.quantile(0.68) > 0.02
    parse = lambda *extra: build_parser().parse_args(["simulate", "--out", "x.txt", *extra])
    assert simulation_config(parse()).lane_wander == 0.0
    assert simulation_config(parse("--lane-wander", "0.35")).lane_wander == 0.35
    with pytest.raises(ConfigError, match="--lane-wander -1.0: SUMO's lcSigma"):
        check_simulation(simulation_config(parse("--lane-wander", "-1")), tmp_path / "x.txt")


def test_prepare_simulated_file(sim_file, tmp_path):
    ds = prepare([sim_file], tmp_path / "sim.npz")
    s = summarize(ds)
    assert s["scenes"] > 200 and s["vehicles_per_scene"]["mean"] > 5
    assert s["preprocessing"]["points_removed_implausible"] == 0  # simulated data has no jumps
    assert "road_frame" not in s and "lanes" not in s  # NGSIM-format lanes: nothing of the lanelets' options


def test_bench_data_command_runs(sim_file, capsys):
    import json as _json

    assert main(["bench", "data", str(sim_file), "--copies", "2"]) == 0
    r = _json.loads(capsys.readouterr().out)
    assert r["recordings"] == 2 and r["rows"] == 2 * len(read_ngsim(sim_file).df) and r["prepare_rows_per_s"] > 0


def test_sim_pretraining_then_real_fine_tuning_resumes_and_records_both_stages(sim_file, tmp_path):
    """Pre-train on SUMO traffic, fine-tune on real NGSIM rows from those weights; the fine-tuning run is
    interrupted, resumed to its last epoch, and its config names both stages."""
    import json
    from dataclasses import replace

    import lightning as L
    import torch

    from conftest import partial_tracks
    from gstcn.data.ngsim import write_ngsim
    from gstcn.data.scenes import SplitConfig
    from gstcn.models.checkpoint import load_model
    from gstcn.training.train import TrainConfig, train

    sim = prepare([sim_file], tmp_path / "sim.npz", split_cfg=SplitConfig(method="random", seed=0))
    pre = train(tmp_path / "sim.npz", tmp_path / "pre", train_cfg=TrainConfig(epochs=1, batch_size=32, patience=0),
                progress=False, train_indices=sim.indices("train")[:64], val_indices=sim.indices("val")[:16])
    raw = tmp_path / "real.txt"
    write_ngsim(partial_tracks(30), raw, layout="txt")
    real = prepare([raw], tmp_path / "real.npz", split_cfg=SplitConfig(method="vehicle", seed=0))
    tr, va = real.indices("train")[:48], real.indices("val")[:16]
    pre_w = load_model(pre).state_dict()

    class Check(L.Callback):  # fine-tuning starts from the pre-trained weights; then a crash after epoch 0
        def on_train_start(self, trainer, module):
            if trainer.current_epoch == 0:
                for k, v in module.model.state_dict().items():
                    assert torch.equal(v, pre_w[k]), k

        def on_train_epoch_end(self, trainer, module):
            if trainer.current_epoch == 0:
                raise RuntimeError("simulated crash")

    cfg = TrainConfig(epochs=3, batch_size=16, patience=0, lr=5e-4, init_from=str(pre))
    run = tmp_path / "fine"
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(tmp_path / "real.npz", run, train_cfg=cfg, progress=False, train_indices=tr, val_indices=va,
              extra_callbacks=[Check()])
    train(tmp_path / "real.npz", run, resume=True, progress=False, train_indices=tr, val_indices=va)
    ck = torch.load(run / "checkpoints" / "last.ckpt", weights_only=False)
    assert ck["epoch"] == 2  # resumed to the last epoch (from last.ckpt, not from the pre-trained weights again)
    c = json.loads((run / "config.json").read_text())
    assert c["train"]["init_from"] == str(pre)
    stages = c["stages"]
    assert len(stages) == 2 and stages[0]["data"] == str((tmp_path / "sim.npz").resolve())
    assert stages[0]["train"]["epochs"] == 1 and stages[1]["data"] == str((tmp_path / "real.npz").resolve())
    # from the pre-trained checkpoint copied out of its run folder, the pre-training is recorded as unknown
    # (it was left out, and the held-out checks then took the run as having trained on its own data only)
    copied = tmp_path / "pre-copy.ckpt"
    copied.write_bytes(pre.read_bytes())
    run2 = tmp_path / "fine-from-copy"
    train(tmp_path / "real.npz", run2, train_cfg=replace(cfg, epochs=1, init_from=str(copied)), progress=False,
          train_indices=tr, val_indices=va)
    stages = json.loads((run2 / "config.json").read_text())["stages"]
    assert stages[0] == {"init_from": str(copied), "trained_on": "unknown"} and len(stages) == 2


@pytest.mark.slow
def test_the_main_job_runs_end_to_end(tmp_path, capsys):
    """`gstcn demo` (the README's main job, short): simulate, prepare, train, evaluate against CV, figure;
    and a simulation too short for its three splits is refused before training, naming --minutes."""
    import json

    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--minutes", "2", "--train-minutes", "0.1"]) == 0
    summary = json.loads((out / "demo.json").read_text())
    assert (out / "scene.png").stat().st_size > 0 and (out / "run" / "checkpoints" / "best.ckpt").exists()
    rep = json.loads((out / "evaluation.json").read_text())
    assert rep["scenes"] > 0 and {"GSTCN", "CV (Kalman)"} <= set(rep["results"])
    assert all(x > 0 for x in rep["results"]["GSTCN"]["mean"]["rmse"])
    assert summary["minutes_total"] > 0
    # called again it reuses the finished training (no second budget of epochs); another --seed is refused
    # before its simulation (a resumed demo: test_training's resume test, the same scenes prepared again)
    best = out / "run" / "checkpoints" / "best.ckpt"
    stamp, _ = best.stat().st_mtime_ns, capsys.readouterr()
    assert main(["demo", "--out", str(out), "--minutes", "2", "--train-minutes", "0.1"]) == 0
    assert best.stat().st_mtime_ns == stamp and "has finished training" in " ".join(capsys.readouterr().out.split())
    assert main(["demo", "--out", str(out), "--minutes", "2", "--seed", "1", "--train-minutes", "0.1"]) == 2
    assert "holds the demo of --minutes 2.0 --seed 0" in capsys.readouterr().err
    assert not (out / "sumo-2min-seed1.txt").exists()
    assert main(["demo", "--out", str(tmp_path / "short"), "--minutes", "1", "--train-minutes", "0.1"]) == 2
    assert "--minutes 1: the simulation gave no test scenes" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "none"), "--train-minutes", "-1"]) == 2
    assert "both must be more than 0" in capsys.readouterr().err
