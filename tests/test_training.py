"""Training (Lightning), checkpoints, resume, DDP, evaluation, predictions in source coordinates."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pandas as pd
import pytest
import torch

from conftest import partial_tracks, weaving_tracks
from gstcn.cli import main
from gstcn.data.ngsim import write_ngsim
from gstcn.data.prepare import prepare
from gstcn.data.scenes import SceneDataset, SplitConfig
from gstcn.errors import ConfigError
from gstcn.evaluation.evaluate import evaluate_all
from gstcn.models.gstcn import GSTCNConfig
from gstcn.models.registry import build_model
from gstcn.predict import predict_arrays, predict_dataset
from gstcn.training.train import SMALL_VALIDATION, TrainConfig, load_model, train, validation_warning


@pytest.fixture(scope="module")
def ngsim_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("ngsim")
    raw = d / "us101.txt"
    write_ngsim(partial_tracks(40), raw, layout="txt")
    ds = prepare([raw], d / "scenes.npz", split_cfg=SplitConfig(method="vehicle", seed=0))
    return raw, d / "scenes.npz", ds


TINY = TrainConfig(epochs=2, batch_size=16, patience=0)


class _Interrupt(L.Callback):
    def __init__(self, after_epoch):
        self.after_epoch = after_epoch

    def on_train_epoch_end(self, trainer, module):
        if trainer.current_epoch == self.after_epoch:
            raise RuntimeError("simulated crash")


def _small_indices(ds, n=40):
    return ds.indices("train")[:n], ds.indices("val")[:20]


def test_save_load_round_trip(ngsim_data, tmp_path, capsys):
    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    best = train(data, tmp_path / "run", GSTCNConfig(), TINY, progress=False, train_indices=tr, val_indices=va)
    # a validation split this small is named as such, on stderr and in the run's config
    assert f"the validation split has only {len(va)} scenes" in capsys.readouterr().err
    m = load_model(best)
    ck = torch.load(best, weights_only=False)
    from gstcn.training.train import PredictorModule
    mod = PredictorModule(**ck["hyper_parameters"])
    mod.load_state_dict(ck["state_dict"])
    mod.eval()
    x = torch.randn(2, 5, 16, 2) * 10
    hm, vm = torch.ones(2, 5, 16, dtype=torch.bool), torch.ones(2, 5, dtype=torch.bool)
    assert torch.equal(m(x, hm, vm), mod(x, hm, vm))
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["model"]["adjacency"] == "reciprocal" and cfg["parameters"] == 40220
    assert cfg["data_summary"]["scenes"] == len(ds)
    assert cfg["warnings"] == [validation_warning(len(va))] and len(va) < SMALL_VALIDATION
    assert validation_warning(SMALL_VALIDATION) is None and validation_warning(SMALL_VALIDATION - 1)
    assert (tmp_path / "run" / "logs" / "version_0" / "metrics.csv").exists()
    assert not list((tmp_path / "run" / "checkpoints").glob(".*tmp*"))  # atomic writes leave no temp files


def test_resume_after_an_interrupted_run(ngsim_data, tmp_path):
    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    cfg = TrainConfig(epochs=4, batch_size=16, patience=0)
    run = tmp_path / "run"
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(data, run, GSTCNConfig(), cfg, progress=False, train_indices=tr, val_indices=va,
              extra_callbacks=[_Interrupt(after_epoch=1)])
    last = run / "checkpoints" / "last.ckpt"
    ck = torch.load(last, weights_only=False)
    steps_per_epoch = int(np.ceil(len(tr) / 16))
    assert ck["epoch"] == 0 and ck["global_step"] == steps_per_epoch  # epoch 0 saved, epoch 1 lost in the crash
    with pytest.raises(ValueError, match="--resume"):
        train(data, run, GSTCNConfig(), cfg, progress=False, train_indices=tr, val_indices=va)
    train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)
    ck = torch.load(last, weights_only=False)
    assert ck["epoch"] == 3 and ck["global_step"] == 4 * steps_per_epoch  # continued, nothing repeated
    assert (run / "logs" / "version_0" / "metrics.csv").exists()  # metrics from before the crash are kept
    assert (run / "logs" / "version_1" / "metrics.csv").exists()


def test_predictions_map_back_to_the_raw_ngsim_file(ngsim_data, tmp_path):
    raw, data, ds = ngsim_data

    class StandStill(torch.nn.Module):  # mean = position at t0: must reproduce the raw file's numbers
        def forward(self, hist, hist_mask, veh_mask):
            mu = hist[:, :, -1:, :].expand(-1, -1, 25, -1)
            sig = torch.ones_like(mu)
            return torch.cat([mu, sig, torch.zeros_like(mu[..., :1])], -1)

    pred = predict_dataset(StandStill(), ds, "test")
    src = pd.read_csv(raw, sep=r"\s+", header=None, usecols=[0, 1, 4, 5], names=["vid", "frame", "x", "y"])
    first = pred[pred["step"] == 1].merge(src, left_on=["vehicle_id", "t0_frame"], right_on=["vid", "frame"])
    assert len(first) == (pred["step"] == 1).sum()
    np.testing.assert_allclose(first["mu_Local_X"], first["x"], atol=2e-3)  # feet, as in the file
    np.testing.assert_allclose(first["mu_Local_Y"], first["y"], atol=2e-3)  # front bumper, as in the file
    np.testing.assert_allclose(pred["cov_Local_XLocal_X"], 1 / 0.3048 ** 2)  # 1 m^2 -> ft^2
    assert set(pred.columns) >= {"scene", "vehicle_id", "frame", "is_centre"}
    assert (pred.groupby("scene")["is_centre"].sum() == 25).all()


def test_in_memory_api_matches_the_dataset_path(ngsim_data):
    raw, _, ds = ngsim_data
    model = build_model("cv", spec=ds.spec)
    i = int(ds.indices("test")[0])
    g = ds.gather([i])
    n = int(g["veh_mask"][0].sum())
    tf = ds.transforms[ds.recordings[0]]
    lengths = ds.trk_length[g["track"][0, :n]].astype(float)
    hist_src = tf.road_to_source(g["hist"][0, :n], lengths[:, None])
    mu, cov = predict_arrays(model, hist_src, transform=tf, lengths=lengths, centre=int(g["centre"][0]))
    df = predict_dataset(model, ds.subset([i]), None)
    ref = df.sort_values(["vehicle_id", "step"])
    order = np.argsort(ds.trk_vid[g["track"][0, :n]], kind="stable")
    np.testing.assert_allclose(mu[order].reshape(-1, 2), ref[["mu_Local_X", "mu_Local_Y"]].to_numpy(), atol=1e-6)
    assert cov.shape == (n, 25, 2, 2)


def test_ddp_on_cpu_with_two_processes(ngsim_data, tmp_path):
    """Two processes, each half the data; --max-time (spent at once) stops both after their first epoch
    together (one stopping alone would leave the other waiting)."""
    _, data, _ = ngsim_data
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    r = subprocess.run([sys.executable, "-m", "gstcn.cli", "train", "--data", str(data), "--run", str(tmp_path / "ddp"),
                        "--epochs", "3", "--max-time", "00:00:00:00", "--accelerator", "cpu", "--devices", "2",
                        "--strategy", "ddp"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "ddp" / "checkpoints" / "last.ckpt").exists()
    ck = torch.load(tmp_path / "ddp" / "checkpoints" / "last.ckpt", weights_only=False)
    n_train = int((SceneDataset.load(data).split == 0).sum())
    assert ck["global_step"] == int(np.ceil(np.ceil(n_train / 2) / 32))  # each process saw half the data
    # the validation RMSE (torchmetrics, states summed over both processes) was logged
    log = pd.read_csv(next((tmp_path / "ddp" / "logs").glob("version_*/metrics.csv")))
    assert np.isfinite(log["val_rmse_avg"].dropna()).all() and len(log["val_rmse_avg"].dropna()) == 1


def test_evaluate_and_predict_commands(ngsim_data, tmp_path, capsys):
    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    best = train(data, tmp_path / "run", GSTCNConfig(), TINY, progress=False, train_indices=tr, val_indices=va)
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(data), "--out", str(tmp_path / "ev")]) == 0
    out = capsys.readouterr().out
    assert "CV (Kalman)" in out and "best_of_5" in out
    rep = json.loads((tmp_path / "ev.json").read_text())
    assert rep["results"]["GSTCN"]["mean"]["scenes"] == len(ds.indices("test"))
    assert len(pd.read_csv(tmp_path / "ev.csv")) == 12  # 3 models (GSTCN, 2 CVs) x (mean, best-of-5) x (all, centre)
    # by maneuver: the lane keepers and changers together are all vehicles seen in the future
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(data), "--by-maneuver", "--no-cv",
                 "--out", str(tmp_path / "man")]) == 0
    groups = json.loads((tmp_path / "man.json").read_text())["results"]["GSTCN"]["groups"]
    rows = pd.read_csv(tmp_path / "man.csv")
    assert set(rows["vehicles"]) == {"all", "centre", "keeps lane", "changes lane"}
    n = groups["keeps lane"]["vehicle_points_at_horizon"] + groups["changes lane"]["vehicle_points_at_horizon"]
    assert n == rep["results"]["GSTCN"]["mean"]["vehicle_points_at_horizon"]
    cal = pd.read_csv(tmp_path / "man-calibration.csv")
    assert set(cal["vehicles"]) == {"all", "keeps lane", "changes lane"} and set(cal["nominal"]) == {"68%", "95%"}
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(data), "--by-history", "--no-cv",
                 "--out", str(tmp_path / "his")]) == 0
    groups = json.loads((tmp_path / "his.json").read_text())["results"]["GSTCN"]["groups"]
    assert set(groups) == {"full history", "entered during history", "gaps in history"}
    # --entering 1: every vehicle but the centre one cut short, seen by every model alike
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(data), "--by-history", "--entering", "1",
                 "--out", str(tmp_path / "ent")]) == 0
    ent = json.loads((tmp_path / "ent.json").read_text())
    assert ent["entering"] == 1.0
    ent_groups = ent["results"]["GSTCN"]["groups"]
    assert ent_groups["entered during history"]["vehicle_points_at_horizon"] > 0
    assert ent_groups["full history"]["vehicle_points_at_horizon"] < groups["full history"]["vehicle_points_at_horizon"]
    n = sum(g["vehicle_points_at_horizon"] for g in groups.values() if g["vehicle_points_at_horizon"])
    assert n == rep["results"]["GSTCN"]["mean"]["vehicle_points_at_horizon"]
    assert main(["predict", "--checkpoint", str(best), "--data", str(data), "--out", str(tmp_path / "p.parquet")]) == 0
    p = pd.read_parquet(tmp_path / "p.parquet")
    assert p["scene"].nunique() == len(ds.indices("test")) and np.isfinite(p["mu_Local_Y"]).all()


def test_gstcn_beats_cv_on_real_us101_commonroad(commonroad_dir, tmp_path):
    """The README's claim: trained on the CommonRoad US-101 train split, better than CV from 2 s on."""
    data = tmp_path / "cr.npz"
    ds = prepare([commonroad_dir], data)
    best = train(data, tmp_path / "run", GSTCNConfig(), TrainConfig(epochs=25, patience=0, seed=0), progress=False)
    rep = evaluate_all({"gstcn": load_model(best), "cv": build_model("cv", spec=ds.spec)}, ds, "test", k=0)
    g, c = rep["results"]["gstcn"]["mean"]["rmse"], rep["results"]["cv"]["mean"]["rmse"]
    assert all(gi < ci for gi, ci in zip(g[1:], c[1:])), (g, c)


def test_augmentation_mirrors_with_canonical_order_and_scales_along_the_road(ngsim_data):
    from gstcn.data.batching import collate_scenes
    from gstcn.training.train import augment

    _, _, ds = ngsim_data
    idx = ds.indices("train")[:24]
    b = collate_scenes(ds, idx)
    torch.manual_seed(0)
    m = augment(b, mirror=1.0)
    for i in range(len(b)):
        n = int(b.veh_mask[i].sum())
        assert int(m.veh_mask[i].sum()) == n and not m.veh_mask[i, n:].any()  # padding stays last
        # the same vehicles, lat mirrored, matched through their track index
        for j in range(n):
            k = int(torch.nonzero(m.track[i] == b.track[i, j])[0, 0])
            assert torch.equal(m.hist[i, k, :, 0], b.hist[i, j, :, 0])
            assert torch.equal(m.hist[i, k, :, 1], -b.hist[i, j, :, 1])
            assert torch.equal(m.fut_mask[i, k], b.fut_mask[i, j])
        assert m.track[i, m.centre[i]] == b.track[i, b.centre[i]]
        assert torch.equal(m.hist[i, m.centre[i], -1], torch.zeros(2))  # the centre is the origin at t0
        # canonical order of the mirrored scene: lanes left to right, front to back inside a lane
        pos = m.hist[i, :n, -1]
        lane = torch.round(pos[:, 1] / 3.66)
        key = lane * 1e5 - pos[:, 0]
        assert (key[1:] >= key[:-1]).all()
    # data prepared front to rear across lanes (its spec's order) stays so when mirrored
    torch.manual_seed(0)
    f = augment(b, mirror=1.0, order="longitudinal")
    for i in range(len(b)):
        n = int(b.veh_mask[i].sum())
        lon, lat = f.hist[i, :n, -1, 0], f.hist[i, :n, -1, 1]
        assert (lon[1:] <= lon[:-1]).all() and not f.veh_mask[i, n:].any()
        tie = lon[1:] == lon[:-1]
        assert (lat[1:][tie] >= lat[:-1][tie]).all()
        assert sorted(f.track[i, :n].tolist()) == sorted(b.track[i, :n].tolist())
        assert f.track[i, f.centre[i]] == b.track[i, b.centre[i]]
    assert torch.equal(augment(b, mirror=0.0).hist, b.hist)  # off: unchanged
    s = augment(b, speed_scale=0.1)
    ratio = s.hist[..., 0][b.hist[..., 0].abs() > 1] / b.hist[..., 0][b.hist[..., 0].abs() > 1]
    assert 0.9 - 1e-6 <= ratio.min() and ratio.max() <= 1.1 + 1e-6 and ratio.std() > 0.01
    assert torch.equal(s.hist[..., 1], b.hist[..., 1])  # lateral motion unchanged


def test_truncated_histories_look_like_vehicles_entering_sensor_range(ngsim_data):
    """``--truncate``: a cut history is what the data pipeline gives a vehicle first seen k points before t0
    (the first kept point repeated backwards, those points flagged unobserved); the centre vehicle, partly
    observed vehicles, padding and the futures are left alone."""
    from gstcn.data.batching import collate_scenes
    from gstcn.data.frame import fill_history
    from gstcn.training.train import augment

    _, _, ds = ngsim_data
    b = collate_scenes(ds, ds.indices("train")[:24])
    torch.manual_seed(0)
    t = augment(b, truncate=0.5)
    cut = (t.hist_mask != b.hist_mask).any(-1)
    full = b.hist_mask.all(-1) & b.veh_mask
    assert cut.any() and not (cut & ~full).any()  # only fully observed real vehicles are cut
    assert not cut[torch.arange(len(b)), b.centre].any()
    frac = cut.sum() / (full.sum() - len(b))
    assert 0.3 < float(frac) < 0.7  # about half of the candidates at p = 0.5
    kept = t.hist_mask[cut]
    assert kept[:, -1].all() and (kept.sum(-1) < b.hist_mask.shape[-1]).all()  # t0 kept, >= 1 point gone
    assert (kept.int().diff(dim=-1) >= 0).all()  # what goes is the start of the history
    refill = fill_history(np.where(t.hist_mask[..., None].numpy(), b.hist.numpy(), np.nan), t.hist_mask.numpy())
    np.testing.assert_allclose(t.hist[cut].numpy(), refill[cut.numpy()], atol=1e-6)
    assert torch.equal(t.hist[~cut], b.hist[~cut]) and torch.equal(t.fut, b.fut)
    assert torch.equal(augment(b, truncate=0.0).hist_mask, b.hist_mask)


def test_dropped_neighbours_are_padding_to_the_model_and_the_loss(ngsim_data, tmp_path):
    """``--drop-neighbours``: removed vehicles are masked out of input and loss (their kept positions change
    nothing in the centre vehicle's prediction); the centre vehicle always stays."""
    from dataclasses import replace

    from gstcn.data.batching import collate_scenes
    from gstcn.training.train import augment

    _, _, ds = ngsim_data
    b = collate_scenes(ds, ds.indices("train")[:24])
    c = torch.arange(len(b))
    assert augment(b, drop_neighbours=0.0) is b
    torch.manual_seed(0)
    half = augment(b, drop_neighbours=0.5)
    others = b.veh_mask.clone()
    others[c, b.centre] = False
    gone = others & ~half.veh_mask
    assert half.veh_mask[c, b.centre].all() and 0.3 < gone.sum() / others.sum() < 0.7
    assert not half.hist_mask[gone].any() and not half.fut_mask[gone].any()
    assert torch.equal(half.hist_mask[half.veh_mask], b.hist_mask[half.veh_mask])
    alone = augment(b, drop_neighbours=1.0)
    assert torch.equal(alone.veh_mask.sum(1), torch.ones(len(b), dtype=torch.long))
    m = build_model("gstcn").eval()
    zeroed = replace(alone, hist=torch.where(alone.veh_mask[..., None, None], alone.hist, torch.zeros_like(b.hist)))
    with torch.no_grad():
        torch.testing.assert_close(m(*alone.inputs)[c, b.centre], m(*zeroed.inputs)[c, b.centre])
        assert not torch.allclose(m(*alone.inputs)[c, b.centre], m(*b.inputs)[c, b.centre])
    from gstcn.errors import ConfigError

    with pytest.raises(ConfigError, match="--drop-neighbours 1.5"):
        train(ngsim_data[1], tmp_path / "run", GSTCNConfig(), TrainConfig(drop_neighbours=1.5), progress=False)


def test_extra_training_data_joins_the_train_split_without_val_or_test_vehicles(ngsim_data, tmp_path):
    from gstcn.training.train import with_extra_data

    _, data, ds = ngsim_data
    raw = tmp_path / "other.txt"
    write_ngsim(partial_tracks(60), raw, layout="txt")  # 20 more vehicles, and the 40 of ngsim_data again
    ex = prepare([raw], tmp_path / "other.npz", split_cfg=SplitConfig(method="vehicle", seed=1))
    joined, rep = with_extra_data(ds, [tmp_path / "other.npz"])
    r = rep[str(tmp_path / "other.npz")]
    held = ds.vehicle_ids(np.r_[ds.indices("val"), ds.indices("test")])
    assert 0 < r["added"] < r["scenes"] and r["dropped_sharing_ids_with_val_test"] > 0
    assert len(joined) == len(ds) + r["added"]
    assert len(joined.indices("train")) == len(ds.indices("train")) + r["added"]
    assert np.array_equal(joined.indices("test"), ds.indices("test"))  # val / test: the main dataset's only
    added = np.arange(len(ds), len(joined))
    assert not np.isin(joined.vehicle_ids(added), held).any()
    # the added scenes are the extra dataset's own scenes, positions and all
    g1 = joined.gather(added[:5])
    keep = np.flatnonzero(~ex.scenes_with_vehicles(held) & (ex.split >= 0))[:5]
    g2 = ex.gather(keep)
    np.testing.assert_array_equal(g1["hist"], g2["hist"])
    np.testing.assert_array_equal(g1["fut_mask"], g2["fut_mask"])
    # every array keeps its type (a bool mask turned int64 once and broke CS-LSTM-M's maneuver labels)
    for k in ("valid", "pos", "lane", "members", "split", "trk_vid"):
        assert getattr(joined, k).dtype == getattr(ds, k).dtype, k
    assert g1["fut_mask"].dtype == bool
    with pytest.raises(ValueError, match="recordings named"):
        ds.concat(ds)
    # --keep-shared-ids EXTRA: that extra dataset keeps its scenes whatever their ids (another site, a
    # simulation), the others are still checked; one not among the extras is refused by name
    import shutil

    from gstcn.errors import ConfigError

    shutil.copy(raw, tmp_path / "sim.txt")  # the same tracks as another recording
    prepare([tmp_path / "sim.txt"], tmp_path / "sim.npz", split_cfg=SplitConfig(method="vehicle", seed=1))
    both, rep2 = with_extra_data(ds, [tmp_path / "other.npz", tmp_path / "sim.npz"],
                                 keep_shared_ids_of=[str(tmp_path / "sim.npz")])
    assert rep2[str(tmp_path / "other.npz")] == r
    kept = rep2[str(tmp_path / "sim.npz")]
    assert kept["added"] == int((ex.split >= 0).sum()) > r["added"] and kept["dropped_sharing_ids_with_val_test"] == 0
    assert len(both.indices("train")) == len(ds.indices("train")) + r["added"] + kept["added"]
    with pytest.raises(ConfigError, match="--keep-shared-ids .*elsewhere.npz: not among --extra-data"):
        with_extra_data(ds, [tmp_path / "other.npz"], keep_shared_ids_of=[tmp_path / "elsewhere.npz"])



def test_a_runs_extra_data_is_recorded_resolved(ngsim_data, tmp_path, monkeypatch):
    """--extra-data typed relative to the folder training ran in is recorded resolved, so what the run trained
    on reads back from any folder (``evaluate --split all``'s refusal, the cross-fitted checks)."""
    from gstcn.models.checkpoint import trained_on

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    write_ngsim(weaving_tracks(seconds=20.0), tmp_path / "extra.txt", layout="txt")
    prepare([tmp_path / "extra.txt"], tmp_path / "extra.npz", split_cfg=SplitConfig(method="vehicle", seed=1))
    monkeypatch.chdir(tmp_path)
    best = train(data, tmp_path / "run", GSTCNConfig(), TrainConfig(epochs=1, batch_size=16, patience=0,
                 extra_data=("extra.npz",), keep_shared_ids_of=("extra.npz",)), progress=False,
                 train_indices=tr, val_indices=va)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["train"]
    assert saved["extra_data"] == saved["keep_shared_ids_of"] == [str(tmp_path.resolve() / "extra.npz")]
    monkeypatch.chdir(tmp_path.parent)
    assert tmp_path.resolve() / "extra.npz" in trained_on(best)


def test_extra_val_validates_on_the_extra_datasets_unseen_val_blocks(tmp_path):
    """--extra-val: an extra dataset's own val-block scenes join validation when none of their vehicles is in
    any main scene; the rest of its val blocks is neither validated nor trained on; val/test futures stay
    ground truth (a main dataset without per-track splits joined to one with them used to lose them)."""
    from gstcn.errors import ConfigError
    from gstcn.training.train import with_extra_data

    write_ngsim(partial_tracks(40), tmp_path / "main.txt", layout="txt")
    write_ngsim(partial_tracks(60), tmp_path / "other.txt", layout="txt")  # the same 40 vehicles and 20 more
    blocks = dict(method="time", block_seconds=10.0)
    ds = prepare([tmp_path / "main.txt"], tmp_path / "main.npz", split_cfg=SplitConfig(**blocks))
    ex = prepare([tmp_path / "other.txt"], tmp_path / "other.npz", split_cfg=SplitConfig(**blocks, seed=3))
    joined, rep = with_extra_data(ds, [tmp_path / "other.npz"], extra_val=True)
    r = rep[str(tmp_path / "other.npz")]
    assert r["added_to_val"] > 0 and r["dropped_own_val_sharing_ids"] > 0 and r["added"] > 0
    assert len(joined) == len(ds) + r["added"] + r["added_to_val"]
    assert len(joined.indices("val")) == len(ds.indices("val")) + r["added_to_val"]
    assert len(joined.indices("train")) == len(ds.indices("train")) + r["added"]
    assert np.array_equal(joined.indices("test"), ds.indices("test"))
    new_val = joined.indices("val")[len(ds.indices("val")):]
    assert new_val.min() >= len(ds)  # the added validation scenes are the extra's ...
    assert not np.isin(joined.vehicle_ids(new_val), ds.vehicle_ids(ds.indices(None))).any()  # ... unseen ones
    held = ds.vehicle_ids(np.r_[ds.indices("val"), ds.indices("test")])
    added_train = joined.indices("train")[len(ds.indices("train")):]
    assert not np.isin(joined.vehicle_ids(added_train), held).any()
    # no scene of the extra's val blocks is trained on: the added train scenes are its train / test blocks
    own_val = ex.split == 1
    ok = ~ex.scenes_with_vehicles(held) & (ex.split >= 0)
    g_train = joined.gather(added_train)
    g_ex = ex.gather(np.flatnonzero(ok & ~own_val))
    np.testing.assert_array_equal(g_train["hist"], g_ex["hist"])
    # every validation future is ground truth, in the main scenes as in the added ones
    main_val = ds.indices("val")
    np.testing.assert_array_equal(joined.gather(main_val)["fut_mask"], ds.gather(main_val)["fut_mask"])
    # the added validation scenes are the extra's own val-block scenes, unseen and whole
    g_val = joined.gather(new_val)
    unseen = ~ex.scenes_with_vehicles(ds.vehicle_ids(ds.indices(None)))
    np.testing.assert_array_equal(g_val["hist"], ex.gather(np.flatnonzero(own_val & ok & unseen))["hist"])
    assert g_val["fut_mask"][np.arange(len(new_val)), joined.sc_centre[new_val]].all()
    # a second extra is checked against the first one's new validation and training vehicles
    write_ngsim(partial_tracks(60), tmp_path / "again.txt", layout="txt")  # the same vehicles again
    prepare([tmp_path / "again.txt"], tmp_path / "again.npz", split_cfg=SplitConfig(**blocks, seed=3))
    two, rep2 = with_extra_data(ds, [tmp_path / "other.npz", tmp_path / "again.npz"], extra_val=True)
    first, second = np.arange(len(joined)), np.arange(len(joined), len(two))
    t1, v1 = first[two.split[first] == 0][len(ds.indices("train")):], new_val
    t2, v2 = second[two.split[second] == 0], second[two.split[second] == 1]
    assert len(t2) > 0 and not np.isin(two.vehicle_ids(t2), two.vehicle_ids(v1)).any()
    assert not np.isin(two.vehicle_ids(v2), two.vehicle_ids(t1)).any()
    assert rep2[str(tmp_path / "again.npz")]["added_to_val"] < r["added_to_val"]
    # an extra that loses every scene to the filters joins as nothing (and the result still saves and loads)
    none = ds.concat(ex.subset(np.array([], np.int64)), split="train")
    none.save(tmp_path / "none.npz")
    assert len(SceneDataset.load(tmp_path / "none.npz")) == len(ds)
    # a vehicle-split extra joined to this time-split dataset: the main val / test futures stay ground truth
    write_ngsim(partial_tracks(60), tmp_path / "veh.txt", layout="txt")
    prepare([tmp_path / "veh.txt"], tmp_path / "veh.npz", split_cfg=SplitConfig(method="vehicle", seed=1))
    mixed, _ = with_extra_data(ds, [tmp_path / "veh.npz"])
    assert mixed.trk_split is not None
    vt = np.r_[ds.indices("val"), ds.indices("test")]
    np.testing.assert_array_equal(mixed.gather(vt)["fut_mask"], ds.gather(vt)["fut_mask"])
    with pytest.raises(ConfigError, match="veh.npz: --extra-val needs"):
        with_extra_data(ds, [tmp_path / "veh.npz"], extra_val=True)
    with pytest.raises(ConfigError, match="--extra-val needs a time"):
        with_extra_data(mixed, [tmp_path / "other.npz"], extra_val=True)
    # random windows overlap across splits: not a validation to add
    prepare([tmp_path / "veh.txt"], tmp_path / "rnd.npz", split_cfg=SplitConfig(method="random", seed=1))
    with pytest.raises(ConfigError, match="rnd.npz: --extra-val needs .* not random split"):
        with_extra_data(ds, [tmp_path / "rnd.npz"], extra_val=True)
    with pytest.raises(ConfigError, match="give --extra-data too"):
        train(tmp_path / "main.npz", tmp_path / "run", GSTCNConfig(), TrainConfig(extra_val=True), progress=False)


def test_main_repeat_shows_the_main_scenes_several_times_per_epoch(tmp_path):
    """--main-repeat R: --data's training scenes R times per epoch, the extra ones once, recorded in the
    run's config; refused without --extra-data or below 1."""
    from gstcn.errors import ConfigError
    from gstcn.training.train import repeat_main, with_extra_data

    tr = np.array([0, 2, 5, 7, 9])
    assert sorted(repeat_main(tr, 6, 3).tolist()) == sorted([0, 2, 5] * 3 + [7, 9])
    assert np.array_equal(repeat_main(tr, 6, 1), tr)
    write_ngsim(partial_tracks(40), tmp_path / "main.txt", layout="txt")
    write_ngsim(partial_tracks(60), tmp_path / "other.txt", layout="txt")
    blocks = dict(method="time", block_seconds=10.0)
    ds = prepare([tmp_path / "main.txt"], tmp_path / "main.npz", split_cfg=SplitConfig(**blocks))
    prepare([tmp_path / "other.txt"], tmp_path / "other.npz", split_cfg=SplitConfig(**blocks, seed=3))
    extra = (str(tmp_path / "other.npz"),)
    joined, _ = with_extra_data(ds, extra)
    n_main, n_extra = len(ds.indices("train")), len(joined.indices("train")) - len(ds.indices("train"))
    assert n_main > 0 and n_extra > 0

    class Seen(L.Callback):
        def __init__(self):
            self.scenes = 0

        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            self.scenes += batch.veh_mask.shape[0]

    for r in (1, 3):
        seen = Seen()
        train(tmp_path / "main.npz", tmp_path / f"run{r}", GSTCNConfig(),
              TrainConfig(epochs=1, batch_size=8, patience=0, extra_data=extra, main_repeat=r), progress=False,
              extra_callbacks=[seen])
        assert seen.scenes == r * n_main + n_extra
        assert json.loads((tmp_path / f"run{r}" / "config.json").read_text())["train"]["main_repeat"] == r
    with pytest.raises(ConfigError, match="give --extra-data too"):
        train(tmp_path / "main.npz", tmp_path / "no-extra", GSTCNConfig(), TrainConfig(main_repeat=2), progress=False)
    with pytest.raises(ConfigError, match="at least 1"):
        train(tmp_path / "main.npz", tmp_path / "zero", GSTCNConfig(), TrainConfig(main_repeat=0, extra_data=extra),
              progress=False)


def _weights(path):
    return {k: v for k, v in torch.load(path, weights_only=True)["state_dict"].items()}


def _straight_and_resumed(data, tmp_path, cfg, tr, va):
    """The same training run twice: uninterrupted (in tmp_path / 'a'), and crashed after epoch 1 then
    resumed (tmp_path / 'b'). -> (the first run's returned checkpoint, both last.ckpt dicts)."""
    straight = train(data, tmp_path / "a", GSTCNConfig(), cfg, progress=False, train_indices=tr, val_indices=va)
    run = tmp_path / "b"
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(data, run, GSTCNConfig(), cfg, progress=False, train_indices=tr, val_indices=va,
              extra_callbacks=[_Interrupt(after_epoch=1)])
    train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)
    return straight, *(torch.load(d / "checkpoints" / "last.ckpt", weights_only=True) for d in (tmp_path / "a", run))


def test_a_resumed_run_ends_where_the_uninterrupted_run_ends(ngsim_data, tmp_path):
    """Crash after epoch 1, resume: the same final epoch, step and weights as an uninterrupted run of the
    same seed (the loader's order is fixed per epoch, the random states travel in the checkpoint), with
    mirror / speed augmentation and dropout drawing from the random generators."""
    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    cfg = TrainConfig(epochs=3, batch_size=16, patience=0, mirror=0.5, speed_scale=0.1)
    straight, a, b = _straight_and_resumed(data, tmp_path, cfg, tr, va)
    assert (a["epoch"], a["global_step"]) == (b["epoch"], b["global_step"]) == (2, 3 * int(np.ceil(len(tr) / 16)))
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    assert straight.name == "best.ckpt"


def test_ema_weights_are_what_the_checkpoint_serves_and_a_resumed_run_keeps_averaging(ngsim_data, tmp_path):
    """With ema the checkpoints' state_dict is the moving average (EMA of the raw weights after every step:
    recomputed here from the raw weights would need every step, so checked as: it differs from the raw
    weights kept beside it, and load_model serves it), and a run interrupted after epoch 1 and resumed ends
    with the same averaged and raw weights as the uninterrupted run; a decay outside [0, 1) is refused."""
    from gstcn.errors import ConfigError

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    cfg = TrainConfig(epochs=3, batch_size=16, patience=0, ema=0.9, select="last")
    _, a, b = _straight_and_resumed(data, tmp_path, cfg, tr, va)
    assert (a["epoch"], a["global_step"]) == (b["epoch"], b["global_step"])
    for key in ("state_dict", "current_model_state"):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), (key, k)
    moved = [k for k, v in a["state_dict"].items() if v.is_floating_point() and
             not torch.allclose(v, a["current_model_state"][k])]
    assert len(moved) > len(a["state_dict"]) // 2, "the averaged weights should differ from the raw ones"
    model = load_model(tmp_path / "a" / "checkpoints" / "best.ckpt")
    for k, v in model.state_dict().items():
        assert torch.equal(v, a["state_dict"]["model." + k]), k
    assert json.loads((tmp_path / "b" / "config.json").read_text())["train"]["ema"] == 0.9
    with pytest.raises(ConfigError, match="--ema 1.0"):
        train(data, tmp_path / "bad", GSTCNConfig(), TrainConfig(epochs=1, ema=1.0), progress=False,
              train_indices=tr, val_indices=va)


def test_best_checkpoint_follows_the_selected_validation_metric(ngsim_data, tmp_path):
    """best.ckpt is the epoch of lowest validation NLL by default, of lowest validation RMSE with
    select='val_rmse_avg' (read back from the logged metrics) and the final epoch with select='last'; the
    choice is in config.json; an unknown metric is refused by name."""
    import csv

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    for select in ("val_nll", "val_rmse_avg", "last"):
        run = tmp_path / select
        train(data, run, GSTCNConfig(), TrainConfig(epochs=4, batch_size=16, patience=0, select=select),
              progress=False, train_indices=tr, val_indices=va)
        rows = [r for r in csv.DictReader(open(run / "logs" / "version_0" / "metrics.csv")) if r.get("val_nll")]
        want = 3 if select == "last" else int(min(rows, key=lambda r: float(r[select]))["epoch"])
        best = torch.load(run / "checkpoints" / "best.ckpt", weights_only=True)
        assert best["epoch"] == want, select
        monitors = [k for k in best["callbacks"] if k.startswith("ModelCheckpoint")]
        if select == "last":  # no checkpoint chosen on a validation metric at all
            assert not any("'monitor': 'val_" in k for k in monitors), monitors
        else:  # the callback that writes best.ckpt watches the selected metric (not only the same epoch by luck)
            assert any(f"'monitor': '{select}'" in k for k in monitors), monitors
        if select == "last":  # the final epoch's weights, the same as last.ckpt's
            last = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
            assert all(torch.equal(v, last["state_dict"][k]) for k, v in best["state_dict"].items())
        assert json.loads((run / "config.json").read_text())["train"]["select"] == select
    with pytest.raises(ValueError, match="--select 'val_ade'"):
        train(data, tmp_path / "bad", GSTCNConfig(), TrainConfig(epochs=1, select="val_ade"), progress=False,
              train_indices=tr, val_indices=va)


def test_cosine_learning_rate_falls_along_a_cosine_over_the_epochs(ngsim_data, tmp_path):
    """With cosine=True epoch e trains at lr (1 + cos(pi e / E)) / 2: the checkpoint after epoch e holds
    the next epoch's rate (the scheduler steps at the end of each epoch), 0 after the last."""
    import math

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    cfg = TrainConfig(epochs=3, batch_size=16, patience=0, cosine=True, lr=2e-3)
    train(data, tmp_path / "run", GSTCNConfig(), cfg, progress=False, train_indices=tr, val_indices=va)
    for name in ("previous.ckpt", "last.ckpt"):
        ck = torch.load(tmp_path / "run" / "checkpoints" / name, weights_only=True)
        want = 2e-3 * (1 + math.cos(math.pi * (ck["epoch"] + 1) / 3)) / 2
        assert ck["optimizer_states"][0]["param_groups"][0]["lr"] == pytest.approx(want, abs=1e-12), name
    assert ck["epoch"] == 2 and ck["optimizer_states"][0]["param_groups"][0]["lr"] == pytest.approx(0, abs=1e-12)
    # its rate is planned over 3 epochs: extending it on resume is refused, as is a second schedule
    with pytest.raises(ValueError, match="cosine learning rate cannot change its epochs"):
        train(data, tmp_path / "run", resume=True, progress=False, train_indices=tr, val_indices=va, epochs=5)
    with pytest.raises(ValueError, match="--cosine and a step schedule"):
        train(data, tmp_path / "step", GSTCNConfig(), TrainConfig(epochs=1, cosine=True, lr_step=2), progress=False,
              train_indices=tr, val_indices=va)


def test_last_checkpoint_every_epoch_damaged_last_falls_back_and_resume_extends(ngsim_data, tmp_path, capsys):
    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    run = tmp_path / "run"
    ck = run / "checkpoints"
    ck.mkdir(parents=True)
    stale = ck / ".last.ckpt.tmp-99999"  # left by a run killed inside a checkpoint write
    stale.write_bytes(b"half a checkpoint")
    train(data, run, GSTCNConfig(), TrainConfig(epochs=2, batch_size=16, patience=0, lr=0.0), progress=False,
          train_indices=tr, val_indices=va)  # lr 0: the validation metric never improves after epoch 0
    assert not stale.exists()
    assert torch.load(ck / "last.ckpt", weights_only=True)["epoch"] == 1  # the final epoch is on disk
    assert torch.load(ck / "previous.ckpt", weights_only=True)["epoch"] == 0
    # a truncated last.ckpt: the previous epoch's checkpoint is used, and the command says so
    data_bytes = (ck / "last.ckpt").read_bytes()
    (ck / "last.ckpt").write_bytes(data_bytes[: len(data_bytes) // 2])
    train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va, epochs=3)
    assert "previous.ckpt" in capsys.readouterr().err
    last = torch.load(ck / "last.ckpt", weights_only=True)
    assert last["epoch"] == 2  # --epochs on resume extends the run (from epoch 0's checkpoint: epochs 1, 2)
    assert json.loads((run / "config.json").read_text())["train"]["epochs"] == 3
    # both damaged: a message naming the files
    (ck / "last.ckpt").write_bytes(b"")
    (ck / "previous.ckpt").write_bytes(b"")
    with pytest.raises(ValueError, match="last.ckpt: unreadable.*previous.ckpt: unreadable"):
        train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)
    (run / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="config.json: the run's config is unreadable"):
        train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)


def test_resume_refuses_other_data_fewer_epochs_than_done_and_a_run_without_its_config(ngsim_data, tmp_path, capsys):
    """--resume goes on with the run's own settings and data: other scenes under --data (the run would train
    and select its best epoch on them while its config names the first), --epochs below the epochs done
    (the config was rewritten before Lightning refused, and every later resume failed) and checkpoints
    without config.json (the settings would be today's options, the optimizer the old run's) are refused,
    leaving the run as it was; the same data moved elsewhere is taken, and recorded."""
    import shutil

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    run = tmp_path / "run"
    train(data, run, GSTCNConfig(), TrainConfig(epochs=2, batch_size=16, patience=0), progress=False,
          train_indices=tr, val_indices=va)
    before = (run / "config.json").read_text()
    with pytest.raises(ConfigError, match=r"--epochs 1 on resume, but the run has done 2 epochs"):
        train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va, epochs=1)
    with pytest.raises(ConfigError, match=r"--epochs 0: a count of at least 1"):
        train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va, epochs=0)
    other = ds.subset(np.arange(len(ds) // 2))
    other.save(tmp_path / "other.npz")
    with pytest.raises(ConfigError, match=r"--data .*other\.npz holds other scenes"):
        train(tmp_path / "other.npz", run, resume=True, progress=False, train_indices=tr, val_indices=va)
    assert (run / "config.json").read_text() == before
    # the run's own file prepared again with other scenes, under the same path
    own = tmp_path / "own.npz"
    shutil.copyfile(data, own)
    cfg = json.loads(before)
    cfg["data"] = str(own.resolve())
    (run / "config.json").write_text(json.dumps(cfg))
    other.save(own)
    with pytest.raises(ConfigError, match=r"holds other scenes now \(prepared again since\?\)"):
        train(own, run, resume=True, progress=False, train_indices=tr, val_indices=va)
    # the same scenes prepared again differ only in how long preparing took (the demo prepares on every call)
    cfg = json.loads(before)
    cfg["data_summary"]["timing"] = {k: v + 1.0 for k, v in cfg["data_summary"]["timing"].items()}
    (run / "config.json").write_text(json.dumps(cfg))
    capsys.readouterr()
    shutil.copyfile(data, tmp_path / "moved.npz")
    train(tmp_path / "moved.npz", run, resume=True, progress=False, train_indices=tr, val_indices=va, epochs=3)
    err = capsys.readouterr().err
    assert "with its own settings" in err and "read from" in err and "moved.npz" in err
    saved = json.loads((run / "config.json").read_text())
    assert saved["data"] == str((tmp_path / "moved.npz").resolve()) and saved["train"]["epochs"] == 3
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["epoch"] == 2
    (run / "config.json").unlink()
    with pytest.raises(ConfigError, match="no config.json"):
        train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)
    # --resume of a folder with nothing of a run (a mistyped --run) is refused, not started as a new run; one
    # killed before its first checkpoint (its config.json only) goes on with its own settings
    with pytest.raises(ConfigError, match="no run to resume here"):
        train(data, tmp_path / "mistyped", resume=True, progress=False, train_indices=tr, val_indices=va)
    assert not (tmp_path / "mistyped").exists()
    early = tmp_path / "early"
    early.mkdir()
    (early / "config.json").write_text(before)
    train(data, early, resume=True, progress=False, train_indices=tr, val_indices=va)
    assert (early / "checkpoints" / "last.ckpt").exists()


def test_resume_passes_over_a_checkpoint_without_training_state(tmp_path):
    """A model-only file where last.ckpt should be (a calibrated checkpoint written over it) cannot go on
    training: the previous epoch's checkpoint is resumed from instead, and the reason named."""
    from gstcn.training.train import resumable_checkpoint

    torch.save({"state_dict": {}, "epoch": 3}, tmp_path / "last.ckpt")
    torch.save({"state_dict": {}, "epoch": 2, "optimizer_states": [], "loops": {}}, tmp_path / "previous.ckpt")
    said = []
    assert resumable_checkpoint(tmp_path, log=said.append) == tmp_path / "previous.ckpt"
    assert "last.ckpt: unreadable" in said[0] and "optimizer and loop states" in said[0]


def test_a_moved_run_folder_resumes_keeping_its_best_epoch(ngsim_data, tmp_path):
    """A run folder moved (or copied) elsewhere and resumed is the same run: its best score so far comes
    with it, so best.ckpt stays the best epoch (Lightning dropped the score where the folder differed, and
    the next epoch became best.ckpt, better or not). lr 0: no later epoch improves on epoch 0."""
    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    train(data, tmp_path / "run", GSTCNConfig(), TrainConfig(epochs=1, batch_size=16, patience=0, lr=0.0),
          progress=False, train_indices=tr, val_indices=va)
    (tmp_path / "run").rename(tmp_path / "moved")
    best = train(data, tmp_path / "moved", resume=True, progress=False, train_indices=tr, val_indices=va, epochs=2)
    assert best == tmp_path / "moved" / "checkpoints" / "best.ckpt"
    assert torch.load(best, weights_only=True)["epoch"] == 0
    assert torch.load(best.with_name("last.ckpt"), weights_only=True)["epoch"] == 1


def test_max_time_stops_at_an_epoch_end_and_resume_goes_on_without_skipping(ngsim_data, tmp_path, capsys):
    """--max-time stops the run at the end of an epoch (Lightning's limit stopped inside one and saved it
    as finished, so the resumed run skipped the rest of its batches); a resumed run gets its own budget."""
    from gstcn.training.train import budget_seconds

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    steps_per_epoch = int(np.ceil(len(tr) / 16))
    run = tmp_path / "run"
    cfg = TrainConfig(epochs=4, batch_size=16, patience=0)
    train(data, run, GSTCNConfig(), cfg, progress=False, train_indices=tr, val_indices=va, max_time="00:00:00:00")
    assert "--max-time: stopping after epoch 1" in capsys.readouterr().err
    ck = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ck["epoch"] == 0 and ck["global_step"] == steps_per_epoch  # one whole epoch
    train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va, max_time="00:01:00:00")
    ck = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ck["epoch"] == 3 and ck["global_step"] == 4 * steps_per_epoch  # nothing skipped
    assert budget_seconds("00:01:30:05") == 5405 and budget_seconds({"minutes": 2}) == 120
    with pytest.raises(ConfigError, match="DD:HH:MM:SS"):
        budget_seconds("90 minutes")


def test_a_checkpoint_that_cannot_be_written_is_named_and_leaves_no_temporary(tmp_path, monkeypatch):
    """A full disk or a read-only folder: the error names the checkpoint (torch's said 'enforce fail at
    inline_container.cc'), the half-written temporary is removed, the earlier checkpoint stays; a run folder
    where nothing can be written is refused before an epoch is trained."""
    from gstcn.training import train as tr

    io = tr.AtomicCheckpointIO()
    io.save_checkpoint({"epoch": 0}, tmp_path / "last.ckpt")

    def full(obj, f):
        Path(f).write_bytes(b"half")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 395136 vs 395060")

    monkeypatch.setattr(tr.torch, "save", full)
    with pytest.raises(OSError, match=r"last\.ckpt: the checkpoint could not be written .*unexpected pos"):
        io.save_checkpoint({"epoch": 1}, tmp_path / "last.ckpt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]
    assert torch.load(tmp_path / "last.ckpt", weights_only=True)["epoch"] == 0
    (tmp_path / "run").write_text("a file where the run folder should be")
    with pytest.raises(OSError, match="checkpoints cannot be written there"):
        tr._check_writable(tmp_path / "run" / "checkpoints")


KILLER = r'''
"""Runs `gstcn train` and SIGKILLs itself at the point named in $GSTCN_TEST_KILL (a test driver)."""
import os, signal, sys

import torch

kind, _, n = os.environ.get("GSTCN_TEST_KILL", "none:0").partition(":")
n, calls = int(n or 0), [0]


def die():
    os.kill(os.getpid(), signal.SIGKILL)


if kind == "save":  # inside the n-th checkpoint write: half the bytes on disk, then killed
    real_save = torch.save

    def save(obj, f, *a, **k):
        calls[0] += 1
        if calls[0] == n:
            import io
            buf = io.BytesIO()
            real_save(obj, buf, *a, **k)
            with open(f, "wb") as fh:
                fh.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            die()
        return real_save(obj, f, *a, **k)
    torch.save = save
elif kind == "replace":  # between writing a checkpoint and renaming it into place (or last -> previous)
    real_replace = os.replace

    def replace(a, b):
        calls[0] += 1
        if calls[0] == n:
            die()
        return real_replace(a, b)
    os.replace = replace
elif kind == "step":  # in the middle of an epoch
    from gstcn.training.train import PredictorModule
    real_step = PredictorModule.training_step

    def step(self, *a):
        calls[0] += 1
        if calls[0] == n:
            die()
        return real_step(self, *a)
    PredictorModule.training_step = step

from gstcn.cli import main
sys.exit(main(sys.argv[1:]))
'''


def test_sigkill_anywhere_then_resume_gives_the_uninterrupted_run(ngsim_data, tmp_path):
    """A real `gstcn train` process killed with SIGKILL at several points - inside checkpoint writes, between
    a write and its rename, in the middle of an epoch - and resumed each time ends at the same epoch and
    step with the same weights (last and best) as an uninterrupted run of the same seed."""
    import os
    import signal
    import subprocess
    import sys

    _, data, ds = ngsim_data
    small = tmp_path / "small.npz"
    keep = np.r_[ds.indices("train")[:48], ds.indices("val")[:16]]
    ds.subset(keep).save(small)
    driver = tmp_path / "killer.py"
    driver.write_text(KILLER)
    args = ["train", "--data", str(small), "--epochs", "4", "--batch-size", "16", "--patience", "0",
            "--mirror", "0.5"]

    def launch(run, kill, resume):
        env = {**os.environ, "GSTCN_TEST_KILL": kill, "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, str(driver), *args, "--run", str(run)] + (["--resume"] if resume else [])
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)

    straight = launch(tmp_path / "straight", "none:0", False)
    assert straight.returncode == 0, straight.stderr[-2000:]
    run = tmp_path / "killed"
    # per launch: where it dies (each launch resumes what the last one left on disk)
    kills = ["save:2", "step:5", "replace:2", "save:1", "step:2", "replace:1", "none:0"]
    codes = []
    for i, kill in enumerate(kills):
        r = launch(run, kill, resume=i > 0)
        codes.append(r.returncode)
        if kill != "none:0":
            assert r.returncode == -signal.SIGKILL, (kill, r.returncode, r.stderr[-2000:])
    assert codes[-1] == 0
    assert not list((run / "checkpoints").glob(".*.tmp-*"))  # the half-written files were cleaned up
    for name in ("last.ckpt", "best.ckpt"):
        a = torch.load(tmp_path / "straight" / "checkpoints" / name, weights_only=True)
        b = torch.load(run / "checkpoints" / name, weights_only=True)
        assert (a["epoch"], a["global_step"]) == (b["epoch"], b["global_step"]), name
        for k, v in a["state_dict"].items():
            assert torch.equal(v, b["state_dict"][k]), (name, k)
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["epoch"] == 3


def test_smoothing_keeps_constant_velocity_removes_noise_and_never_reads_the_future(ngsim_data, tmp_path):
    """``--smooth``: local linear fits keep a constant-velocity track exactly (at its ends and around
    unobserved points too), take most of a white jitter out, smooth history and future each on its own
    (the smoothed history does not depend on the future) and keep a late-entering vehicle's filled points
    equal to its first observed one; ``--smooth-mode whole`` smooths each track as one (its history then
    does depend on the future, as an offline-smoothed recording's does) and keeps the line too."""
    from dataclasses import replace

    from gstcn.data.batching import collate_scenes
    from gstcn.data.frame import fill_history
    from gstcn.errors import ConfigError
    from gstcn.training.train import augment, local_linear, smooth_tracks

    g = torch.Generator().manual_seed(0)
    B, N, T, F = 64, 3, 16, 25
    t = torch.arange(T + F, dtype=torch.float32)
    v = torch.randn(B, N, 1, 2, generator=g) * torch.tensor([10.0, 0.5]) / 5  # m per step
    line = torch.randn(B, N, 1, 2, generator=g) * 20 + v * t.view(1, 1, -1, 1)
    mask = torch.ones(B, N, T + F, dtype=torch.bool)
    mask[:, 0, 5] = False  # a missed point in the middle of the history
    sigma = torch.linspace(0.5, 3.0, B)
    torch.testing.assert_close(local_linear(line, mask, sigma)[mask], line[mask], atol=1e-3, rtol=0)
    noisy = line + torch.randn(line.shape, generator=g) * 0.1
    h, f = smooth_tracks(noisy[:, :, :T], mask[:, :, :T], noisy[:, :, T:], mask[:, :, T:], torch.full((B,), 2.0))
    err = lambda x, ref, m: float((x - ref)[m].pow(2).mean().sqrt())
    assert err(h, line[:, :, :T], mask[:, :, :T]) < 0.7 * err(noisy[:, :, :T], line[:, :, :T], mask[:, :, :T])
    assert err(f, line[:, :, T:], mask[:, :, T:]) < 0.6 * err(noisy[:, :, T:], line[:, :, T:], mask[:, :, T:])
    h2, _ = smooth_tracks(noisy[:, :, :T], mask[:, :, :T], noisy[:, :, T:] + 5.0, mask[:, :, T:], torch.full((B,), 2.0))
    assert torch.equal(h, h2)
    # unobserved points refilled from the smoothed observed ones as fill_history fills them: vehicle 1 entered
    # at point 7 (points 0-6 hold point 7), vehicle 0 missed point 5 (it holds point 4), vehicle 2 has a hole
    # at the end (points 13-15 hold point 12)
    late = mask[:, :, :T].clone()
    late[:, 1, :7] = False
    late[:, 2, 13:] = False
    filled = torch.from_numpy(fill_history(noisy[:, :, :T].numpy(), late.numpy()))
    hl, _ = smooth_tracks(filled, late, noisy[:, :, T:], mask[:, :, T:], torch.full((B,), 2.0))
    assert torch.equal(hl[:, 1, :7], hl[:, 1, 7:8].expand(-1, 7, -1))
    assert torch.equal(hl[:, 0, 5], hl[:, 0, 4]) and torch.equal(hl[:, 2, 13:], hl[:, 2, 12:13].expand(-1, 3, -1))
    assert not torch.equal(hl[:, 0, 4], filled[:, 0, 4])  # (the observed ones did move)
    # smoothed whole, as recordings are offline: the line stays, the history now depends on the future, and
    # its last point (a two-sided fit) is nearer the truth than the one-sided fit of history alone
    hw, fw = smooth_tracks(noisy[:, :, :T], mask[:, :, :T], noisy[:, :, T:], mask[:, :, T:], torch.full((B,), 2.0),
                           whole=True)
    lw, _ = smooth_tracks(line[:, :, :T], mask[:, :, :T], line[:, :, T:], mask[:, :, T:], sigma, whole=True)
    torch.testing.assert_close(lw[mask[:, :, :T]], line[:, :, :T][mask[:, :, :T]], atol=1e-3, rtol=0)
    hw2, _ = smooth_tracks(noisy[:, :, :T], mask[:, :, :T], noisy[:, :, T:] + 5.0, mask[:, :, T:],
                           torch.full((B,), 2.0), whole=True)
    assert not torch.equal(hw[:, :, -1], hw2[:, :, -1])
    end = torch.zeros_like(mask[:, :, :T])
    end[:, :, -1] = True
    assert err(hw, line[:, :, :T], end) < 0.8 * err(h, line[:, :, :T], end)
    assert err(fw, line[:, :, T:], mask[:, :, T:]) < err(f, line[:, :, T:], mask[:, :, T:])

    _, _, ds = ngsim_data
    b = collate_scenes(ds, ds.indices("train")[:24])
    assert augment(b, smooth=0.0) is b
    s = augment(b, smooth=1.0)
    assert torch.equal(s.hist_mask, b.hist_mask) and torch.equal(s.fut_mask, b.fut_mask)
    moved = (s.hist - b.hist).abs().amax(dim=(1, 2, 3))
    assert (moved > 0).all() and float(moved.max()) < 2.0  # every scene smoothed, none moved far
    c = torch.arange(len(b))
    assert torch.equal(s.hist[c, s.centre, -1], torch.zeros(len(b), 2))  # the origin: the centre at t0, as in data
    assert torch.equal(s.fut[~s.fut_mask], b.fut[~b.fut_mask])  # no truth stays no truth
    w = augment(b, smooth=1.0, smooth_mode="whole")
    assert torch.equal(w.hist[c, w.centre, -1], torch.zeros(len(b), 2)) and not torch.equal(w.hist, s.hist)
    with pytest.raises(ConfigError, match="--smooth 2"):
        train(ngsim_data[1], tmp_path / "run", GSTCNConfig(), replace(TINY, smooth=2.0), progress=False)
    with pytest.raises(ConfigError, match="--smooth-mode 'offline'"):
        train(ngsim_data[1], tmp_path / "run", GSTCNConfig(), replace(TINY, smooth=0.3, smooth_mode="offline"),
              progress=False)
    with pytest.raises(ConfigError, match="without --smooth"):
        train(ngsim_data[1], tmp_path / "run", GSTCNConfig(), replace(TINY, smooth_mode="whole"), progress=False)


def test_a_run_folder_is_trained_by_one_process_at_a_time(ngsim_data, tmp_path, monkeypatch):
    """While one process trains a run (it holds <run>/.lock), a second one, resuming or not, is refused before
    it reads or removes anything of the run (its checkpoints' temporaries were the first's to write); the lock
    goes with the process that held it."""
    import fcntl

    _, data, ds = ngsim_data
    tr, va = _small_indices(ds)
    run = tmp_path / "run"
    train(data, run, GSTCNConfig(), TrainConfig(epochs=1, batch_size=16, patience=0), progress=False,
          train_indices=tr, val_indices=va)
    held = open(run / ".lock", "a")  # as another process training it would hold it
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    temp = run / "checkpoints" / ".last.ckpt.tmp-12345"
    temp.write_bytes(b"being written")
    with pytest.raises(ConfigError, match="another process is training this run"):
        train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va, epochs=2)
    assert temp.exists()
    # another process of the launcher's own run (a DDP rank, an srun task) trains under its lock
    monkeypatch.setenv("SLURM_PROCID", "1")
    train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)
    monkeypatch.delenv("SLURM_PROCID")
    held.close()
    train(data, run, resume=True, progress=False, train_indices=tr, val_indices=va)
