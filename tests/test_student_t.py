"""The Student-t predictive distribution (``--distribution student-t``): its maths in gaussian.py (NLL,
ellipses, samples), the metrics that use it, and the degrees of freedom travelling from training through
the checkpoint into evaluate, predict, the exported files and the online predictor."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.stats import f as f_dist
from scipy.stats import multivariate_t

from conftest import random_params as _params
from conftest import two_epoch_run
from gstcn import gaussian
from gstcn.cli import main
from gstcn.evaluation.metrics import TrajectoryMetrics, best_of_k
from gstcn.spec import SceneSpec


def test_student_t_nll_is_scipys_t_with_that_covariance_and_tends_to_the_gaussian():
    p = _params()
    y = torch.randn(40, 2, generator=torch.Generator().manual_seed(2)).double() * 4
    for v in (2.3, 4.0, 12.0):
        dof = torch.tensor(v, dtype=torch.float64)
        got = gaussian.nll(p, y, dof).numpy()
        cov = gaussian.covariance(p).numpy() * (v - 2) / v  # scipy's shape matrix: the t's scale
        want = [-multivariate_t(loc=p[i, :2].numpy(), shape=cov[i], df=v).logpdf(y[i].numpy()) for i in range(40)]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    big = torch.tensor(1e7, dtype=torch.float64)
    np.testing.assert_allclose(gaussian.nll(p, y, big).numpy(), gaussian.nll(p, y).numpy(), rtol=1e-3)
    # the t gives a far outlier a much smaller NLL than the Gaussian of the same covariance does
    far = p[:, :2] + 8 * p[:, 2:4]
    assert (gaussian.nll(p, far, torch.tensor(3.0, dtype=torch.float64)) < gaussian.nll(p, far) - 5).all()
    # the figures' density is the same t's (and integrates to 1)
    g = np.linspace(-80, 80, 1601)
    gx, gy = np.meshgrid(g, g)
    one = p[:1].numpy()
    dens = gaussian.density(one, gx, gy, [3.5])
    assert dens.sum() * (g[1] - g[0]) ** 2 == pytest.approx(1.0, abs=2e-3)
    at = np.array([[float(y[0, 0])]]), np.array([[float(y[0, 1])]])
    assert math.log(gaussian.density(one, *at, [3.5])[0, 0]) == pytest.approx(
        -float(gaussian.nll(p[:1], y[:1], torch.tensor(3.5, dtype=torch.float64))[0]), rel=1e-9)


def test_student_t_ellipses_by_hand():
    """dof 3: the 68% ellipse has d2 = (3 - 2) (0.32^(-2/3) - 1) = 1.1375 (under the covariance), the 95%
    one 6.368; the Gaussian's are 2.279 and 5.991 (a narrower core, a wider tail). Points at d2 = 1, 1.5,
    6.2 and 16 of a unit covariance: 1 and 3 of 4 inside the t's, 2 and 2 inside the Gaussian's."""
    r68 = gaussian.ellipse_radius2(0.68, torch.tensor([3.0], dtype=torch.float64))
    r95 = gaussian.ellipse_radius2(0.95, torch.tensor([3.0], dtype=torch.float64))
    assert float(r68[0]) == pytest.approx(0.32 ** (-2 / 3) - 1) and float(r95[0]) == pytest.approx(0.05 ** (-2 / 3) - 1)
    # against scipy: d2 v / (v - 2) / 2 (the distance under the t's scale, halved) follows F(2, v)
    for v in (2.5, 3.0, 5.0, 30.0):
        for level in (0.5, 0.68, 0.95):
            r2 = float(gaussian.ellipse_radius2(level, torch.tensor(v, dtype=torch.float64)))
            assert f_dist.cdf(r2 * v / (v - 2) / 2, 2, v) == pytest.approx(level, abs=1e-10)
    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=1)
    params = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64).expand(1, 4, 1, 5)
    fut = torch.tensor([[1.0, 0.0], [0.0, math.sqrt(1.5)], [math.sqrt(6.2), 0.0], [0.0, 4.0]], dtype=torch.float64)
    fut = fut.view(1, 4, 1, 2)
    mask, centre = torch.ones(1, 4, 1, dtype=torch.bool), torch.tensor([0])
    t, g = TrajectoryMetrics(spec), TrajectoryMetrics(spec)
    t.update(params[..., :2], fut, mask, centre, params, torch.tensor([3.0], dtype=torch.float64))
    g.update(params[..., :2], fut, mask, centre, params)
    rt, rg = t.compute(), g.compute()
    assert rt["coverage"]["0.68"] == pytest.approx([0.25]) and rt["coverage"]["0.95"] == pytest.approx([0.75])
    assert rg["coverage"]["0.68"] == pytest.approx([0.5]) and rg["coverage"]["0.95"] == pytest.approx([0.5])


def _trajectory_params(F=6):
    t = torch.arange(1, F + 1, dtype=torch.float64)
    return torch.stack([4 * t, 0.1 * t * t, 0.3 * t, 0.1 + 0.05 * t, torch.linspace(-0.6, 0.7, F, dtype=torch.float64)],
                       -1).view(1, 1, F, 5)


def test_t_trajectory_samples_keep_every_steps_mean_covariance_and_t_marginal():
    """Different dof per step: every step's samples have the predicted mean and covariance and fill the
    t's ellipses to their levels (so the marginals are the t's, not Gaussians with that covariance); one
    uniform per trajectory makes the steps co-move."""
    p = _trajectory_params()
    dof = torch.tensor([5.0, 6.0, 8.0, 10.0, 20.0, 40.0], dtype=torch.float64)
    n = 200_000
    s = gaussian.sample_trajectories(p, n, torch.Generator().manual_seed(0), dof)[:, 0, 0]  # [n, F, 2]
    cov = gaussian.covariance(p)[0, 0]
    for t in range(p.shape[2]):
        sd = p[0, 0, t, 2:4]
        np.testing.assert_allclose(s[:, t].mean(0), p[0, 0, t, :2], atol=float(5 * sd.max() / n ** 0.5))
        np.testing.assert_allclose(torch.cov(s[:, t].T), cov[t], rtol=0.05, atol=0.003)
        d2 = gaussian.mahalanobis2(p[0, 0, t].expand(n, 5), s[:, t])
        for level in (0.5, 0.68, 0.95, 0.99):
            inside = float((d2 <= gaussian.ellipse_radius2(level, dof[t])).double().mean())
            assert inside == pytest.approx(level, abs=0.005)
        # a Gaussian's ellipses would hold too many at 68% and too few at 99% for dof 5
        if t == 0:
            assert float((d2 <= gaussian.ellipse_radius2(0.68)).double().mean()) > 0.70
            assert float((d2 <= gaussian.ellipse_radius2(0.99)).double().mean()) < 0.985
    z = (s[..., 0] - p[0, 0, :, 0]) / p[0, 0, :, 2]
    assert torch.corrcoef(z[:, [0, -1]].T)[0, 1] > 0.9  # dof 5 against 40: co-moving, not proportional
    pt = gaussian.sample(p, 50_000, torch.Generator().manual_seed(1), dof)[:, 0, 0]  # point by point
    d2 = gaussian.mahalanobis2(p[0, 0, 0].expand(50_000, 5), pt[:, 0])
    assert float((d2 <= gaussian.ellipse_radius2(0.95, dof[0])).double().mean()) == pytest.approx(0.95, abs=0.005)


def test_best_of_k_t_samples_is_no_worse_than_the_mean_on_data_from_the_predicted_t():
    p = _trajectory_params().expand(1, 2000, -1, -1).clone()
    dof = torch.full((p.shape[2],), 4.0, dtype=torch.float64)
    fut = gaussian.draw(p, 1, torch.Generator().manual_seed(2), "trajectory", dof)[0]
    mask = torch.ones(p.shape[:3], dtype=torch.bool)
    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=p.shape[2])
    mean, bok = TrajectoryMetrics(spec), TrajectoryMetrics(spec)
    mean.update(p[..., :2], fut, mask, torch.tensor([0]), p, dof)
    bok.update(best_of_k(p, fut, mask, 5, torch.Generator().manual_seed(3), dof=dof), fut, mask, torch.tensor([0]))
    m, b = mean.compute(), bok.compute()
    assert b["ade"] < 0.75 * m["ade"] and b["rmse_avg"] < m["rmse_avg"]
    assert m["coverage"]["0.68"] == pytest.approx([0.68] * len(m["coverage"]["0.68"]), abs=0.04)


@pytest.fixture(scope="module")
def t_run(tmp_path_factory):
    """Two epochs of GSTCN with --distribution student-t on 40 s of synthetic traffic."""
    return two_epoch_run(tmp_path_factory.mktemp("t"), "student-t")


def test_dof_is_learned_and_travels_through_checkpoint_evaluate_predict_export_and_online(t_run, capsys):
    from gstcn.deploy.export import OnnxPredictor, available, load_torchscript, optimize
    from gstcn.deploy.online import OnlinePredictor
    from gstcn.models.checkpoint import load_model

    d, npz, ck = t_run
    cfg = json.loads((d / "run" / "config.json").read_text())
    assert cfg["model"]["distribution"] == "student-t"
    model = load_model(ck)
    dof = gaussian.dof_of(model).detach().double()
    assert dof.shape == (25,) and (dof > 2).all() and not torch.allclose(dof, torch.full_like(dof, 10.0))
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(ck), "--data", str(npz), "--out", str(d / "ev")]) == 0
    rep = json.loads((d / "ev.json").read_text())
    g = rep["results"]["GSTCN"]["mean"]
    np.testing.assert_allclose(g["dof"], dof[[4, 9, 14, 19, 24]].numpy(), rtol=1e-6)
    assert "dof" not in rep["results"]["CV (Kalman)"]["mean"]  # the Gaussian baselines stay Gaussian
    # the report's NLL and coverage are the t's: recomputed here from the model's outputs
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset

    ds = SceneDataset.load(npz)
    m = TrajectoryMetrics(ds.spec, (0.68, 0.95))
    with torch.no_grad():
        for b in scene_loader(ds, ds.indices("test"), 128):
            p = model(*b.inputs).double()
            m.update(p[..., :2], b.fut.double(), b.fut_mask, b.centre, p, dof)
    mine = m.compute()
    assert g["nll"] == pytest.approx(mine["nll"], rel=1e-9)
    assert g["coverage"]["0.68"] == pytest.approx(mine["coverage"]["0.68"])
    # and its best of 5 draws from the t: the same draws again (seed 0, batch by batch), unlike the Gaussian's
    bests = {}
    for name, d_ in (("t", dof), ("gaussian", None)):
        gen, acc = torch.Generator().manual_seed(0), TrajectoryMetrics(ds.spec)
        with torch.no_grad():
            for b in scene_loader(ds, ds.indices("test"), 128):
                p = model(*b.inputs).double()
                fut = b.fut.double()
                acc.update(best_of_k(p, fut, b.fut_mask, 5, gen, dof=d_), fut, b.fut_mask, b.centre)
        bests[name] = acc.compute()["rmse"]
    assert rep["results"]["GSTCN"]["best_of_5"]["rmse"] == pytest.approx(bests["t"], rel=1e-9)
    assert bests["t"] != pytest.approx(bests["gaussian"], rel=1e-6)
    assert main(["predict", "--checkpoint", str(ck), "--data", str(npz), "--out", str(d / "p.csv"),
                 "--samples", "2"]) == 0
    p = pd.read_csv(d / "p.csv")
    means = p[p["sample"] == 0]
    np.testing.assert_allclose(means.groupby("step")["dof"].first().to_numpy(), dof.numpy(), rtol=1e-6)
    # exported files and every deployed path keep the dof (NLL, ellipses, samples stay the t's)
    assert main(["export", "--checkpoint", str(ck), "--out", str(d / "m.onnx")]) == 0
    assert main(["export", "--checkpoint", str(ck), "--format", "torchscript", "--out", str(d / "m.pt")]) == 0
    # (bf16 only where the CPU has the instructions: an AMD EPYC without avx512 has none)
    paths = [optimize(model, b) for b in ("fused", "torchscript", "compile", "eager-bf16") if available(b)[0]]
    assert len(paths) >= 3
    for pred in [OnnxPredictor(d / "m.onnx"), load_torchscript(d / "m.pt")] + paths:
        np.testing.assert_allclose(gaussian.dof_of(pred).detach().double().numpy(), dof.numpy(), rtol=1e-6)
    assert model.dof().requires_grad and "dof" not in vars(model)  # the model's own dof stays a learned one
    online = OnlinePredictor(model)
    for k in range(16):
        out = online.update(k * 0.2, [1, 2], [(20 * k * 0.2, 1.8), (30 + 22 * k * 0.2, 5.5)])
    np.testing.assert_allclose(out.dof, dof.numpy(), rtol=1e-6)
    out.dof[:] = 100.0  # the caller's copy: the next call's dof are the model's still
    np.testing.assert_allclose(online.update(16 * 0.2, [1, 2], [(64.0, 1.8), (100.4, 5.5)]).dof, dof.numpy(), rtol=1e-6)


def test_an_ensemble_of_t_models_is_a_t_and_init_from_a_gaussian_model_starts_a_t_run(tmp_path):
    from gstcn.models.ensemble import Ensemble
    from gstcn.models.registry import build_model
    from gstcn.training.train import _load_init_weights

    torch.manual_seed(0)
    a, b = (build_model("gstcn", {"distribution": "student-t"}) for _ in range(2))
    with torch.no_grad():
        b.student_dof.raw.add_(1.0)
    np.testing.assert_allclose(gaussian.dof_of(Ensemble([a, b])).numpy(),
                               ((a.dof() + b.dof()) / 2).detach().double().numpy(), rtol=1e-12)
    assert gaussian.dof_of(Ensemble([a, build_model("gstcn")])) is None  # with a Gaussian member: Gaussian
    gauss, t = build_model("gstcn"), build_model("gstcn", {"distribution": "student-t"})
    _load_init_weights(t, gauss.state_dict(), tmp_path / "g.ckpt")
    assert torch.equal(t.head.weight, gauss.head.weight) and float(t.dof()[0]) == pytest.approx(10.0)
    with pytest.raises(ValueError, match="unexpected.*student_dof"):
        _load_init_weights(build_model("gstcn"), t.state_dict(), tmp_path / "t.ckpt")


def test_fit_dof_recovers_the_tails_of_known_student_t_draws():
    """``training.calibrate.fit_dof``: d2 of a bivariate t with v dof and that covariance is (v - 2) chi2_2 /
    chi2_v; the fitted dof come back within a few percent and their ellipses hold the nominal shares."""
    from gstcn.training.calibrate import coverage, fit_dof

    rng = np.random.default_rng(0)
    v = np.array([2.6, 4.0, 9.0])
    d2 = (v - 2) * rng.chisquare(2, (40000, 3)) / rng.chisquare(v, (40000, 3))
    d2[::7, 1] = np.nan  # no truth at some points
    fitted = fit_dof(d2)
    np.testing.assert_allclose(fitted, v, rtol=0.08)
    np.testing.assert_allclose(coverage(d2, fitted), [[0.68] * 3, [0.95] * 3], atol=0.01)
    gauss = rng.chisquare(2, (40000, 1))  # Gaussian errors: the largest dof allowed, or near it
    assert fit_dof(gauss)[0] > 50


def test_calibrate_refits_only_the_dof_and_every_reader_sees_them(t_run, tmp_path, capsys):
    """``gstcn calibrate``: a new checkpoint whose network gives the same outputs, whose dof are the fit's
    (evaluate's coverage on the fitted split is the fit's own), NLL there no higher; Gaussians refused."""
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset
    from gstcn.models.checkpoint import load_model, read_checkpoint

    d, npz, ck = t_run
    out = tmp_path / "cal.ckpt"
    assert main(["calibrate", "--checkpoint", str(ck), "--data", str(npz), "--split", "val", "--folds", "2",
                 "--out", str(out)]) == 0
    assert "cross-fitted over 2 folds" in capsys.readouterr().out
    rec = read_checkpoint(out)["calibration"]
    before, after = load_model(ck), load_model(out)
    np.testing.assert_allclose(gaussian.fixed_dof(after).numpy(), rec["dof_after"], rtol=1e-4)
    np.testing.assert_allclose(gaussian.fixed_dof(before).numpy(), rec["dof_before"], rtol=1e-4)
    assert rec["nll_gain"] >= 0
    crossed = np.array(rec["coverage_cross_fitted"])
    assert crossed.shape == (2, 25) and ((crossed >= 0) & (crossed <= 1)).all()
    assert np.abs(crossed - np.array(rec["coverage_after"])).max() < 0.15  # near the in-sample fit, not it
    assert not np.array_equal(crossed, np.array(rec["coverage_after"]))
    assert "optimizer_states" not in read_checkpoint(out)  # a model to use, not a run to resume
    ds = SceneDataset.load(npz)
    with torch.no_grad():
        for b in scene_loader(ds, ds.indices("val"), 64):
            torch.testing.assert_close(after(*b.inputs), before(*b.inputs))
    reps = {}
    for name, c in (("before", ck), ("after", out)):
        assert main(["evaluate", "--checkpoint", str(c), "--data", str(npz), "--split", "val", "--samples", "0",
                     "--no-cv", "--out", str(tmp_path / name)]) == 0
        reps[name] = json.loads((tmp_path / f"{name}.json").read_text())["results"]["GSTCN"]["mean"]
    steps = [4, 9, 14, 19, 24]  # the report's horizons 1..5 s at 5 Hz
    for i, level in enumerate(("0.68", "0.95")):
        np.testing.assert_allclose(reps["after"]["coverage"][level], np.array(rec["coverage_after"][i])[steps],
                                   atol=1e-4)  # the record keeps 4 decimals
    assert reps["after"]["nll"] <= reps["before"]["nll"] + 1e-9
    # a Gaussian model has no dof to refit; the source checkpoint is never overwritten
    gauss = d / "gauss-run"
    assert main(["train", "--data", str(npz), "--run", str(gauss), "--epochs", "1", "--patience", "0",
                 "--batch-size", "8"]) == 0
    capsys.readouterr()
    assert main(["calibrate", "--checkpoint", str(gauss / "checkpoints" / "last.ckpt"), "--data", str(npz),
                 "--out", str(tmp_path / "g.ckpt")]) == 2
    assert "predicts Gaussians" in capsys.readouterr().err
    assert main(["calibrate", "--checkpoint", str(ck), "--data", str(npz), "--out", str(ck)]) == 2
    assert "must not replace" in capsys.readouterr().err
    # nor fitted on scenes the run trained on (accepted before, recorded as if held out)
    assert main(["calibrate", "--checkpoint", str(ck), "--data", str(npz), "--split", "train", "--out",
                 str(tmp_path / "t.ckpt")]) == 2
    assert re.search(r"its run trained on (\d+) of the \1 train windows", capsys.readouterr().err)
    # a run (and its data) moved elsewhere: the file its config names is gone, so the check cannot be made
    # and is said to be skipped, as for a checkpoint without a config (it was refused)
    import shutil

    moved = tmp_path / "moved-run"
    shutil.copytree(ck.parent.parent, moved)
    cfg = json.loads((moved / "config.json").read_text())
    cfg["data"] = str(tmp_path / "gone.npz")
    (moved / "config.json").write_text(json.dumps(cfg))
    assert main(["calibrate", "--checkpoint", str(moved / "checkpoints" / ck.name), "--data", str(npz), "--out",
                 str(tmp_path / "m.ckpt")]) == 0
    assert "is not checked" in capsys.readouterr().err
    # nor a run's own files (a calibrated last.ckpt, holding no training state, broke --resume)
    assert main(["calibrate", "--checkpoint", str(ck), "--data", str(npz), "--out",
                 str(ck.parent / ("best.ckpt" if ck.name == "last.ckpt" else "last.ckpt"))]) == 2
    assert "a training run's own checkpoint" in capsys.readouterr().err


def test_predict_arrays_gives_a_per_step_ts_dof_to_every_vehicle(t_run):
    from gstcn.models.checkpoint import load_model
    from gstcn.predict import predict_arrays

    _, _, ck = t_run
    model = load_model(ck).eval()
    hist = np.cumsum(np.full((3, model.spec.hist_steps, 2), [2.0, 0.0]), axis=1) + np.array([[0, 0], [10, 3.7],
                                                                                            [-12, -3.7]])[:, None]
    mean, cov, dof = predict_arrays(model, hist, return_dof=True)
    assert dof.shape == (3, model.spec.fut_steps)
    np.testing.assert_allclose(dof, np.broadcast_to(gaussian.fixed_dof(model).numpy(), dof.shape), rtol=1e-6)
