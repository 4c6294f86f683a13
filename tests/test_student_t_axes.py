"""The independent-axes Student-t (``--distribution student-t-axes``, ``dof`` [F, 2]): its NLL against
scipy's univariate t's, its ellipses by quadrature against many draws, its samples (mean, covariance,
independent axes), and the degrees of freedom pairs travelling from training into evaluate, predict, the
exported files and the online predictor; the tools that only know the bivariate t refuse it."""
from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.stats import spearmanr
from scipy.stats import t as t_dist

from conftest import random_params as _params
from conftest import two_epoch_run
from gstcn import gaussian
from gstcn.cli import main
from gstcn.evaluation.metrics import TrajectoryMetrics
from gstcn.spec import SceneSpec


def test_axes_nll_is_two_univariate_t_of_the_whitened_error_and_tends_to_the_gaussian():
    p = _params()
    y = torch.randn(40, 2, generator=torch.Generator().manual_seed(2)).double() * 4
    for va, vb in ((2.3, 9.0), (4.0, 4.0), (12.0, 3.1)):
        dof = torch.tensor([[va, vb]], dtype=torch.float64)
        got = gaussian.nll(p, y, dof).numpy()
        mx, my, sx, sy, r = p.numpy().T
        za = (y[:, 0].numpy() - mx) / sx
        zb = ((y[:, 1].numpy() - my) / sy - r * za) / np.sqrt(1 - r * r)
        sa, sb = math.sqrt((va - 2) / va), math.sqrt((vb - 2) / vb)  # unit variance: scale sqrt((v - 2) / v)
        want = (-(t_dist.logpdf(za, va, scale=sa) + t_dist.logpdf(zb, vb, scale=sb))
                + np.log(sx * sy * np.sqrt(1 - r * r)))
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    big = torch.full((1, 2), 1e7, dtype=torch.float64)
    np.testing.assert_allclose(gaussian.nll(p, y, big).numpy(), gaussian.nll(p, y).numpy(), rtol=1e-3)
    # with the same dof it is another density than the bivariate t: a point far out along one axis only
    # is likelier under independent axes (the other axis need not be far out too)
    one = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0]], dtype=torch.float64)
    far = torch.tensor([[6.0, 0.0]], dtype=torch.float64)
    assert float(gaussian.nll(one, far, torch.tensor([[3.0, 3.0]], dtype=torch.float64))) < \
        float(gaussian.nll(one, far, torch.tensor([3.0], dtype=torch.float64)))
    # the figures' density is the same (and integrates to 1)
    g = np.linspace(-80, 80, 1601)
    gx, gy = np.meshgrid(g, g)
    dens = gaussian.density(p[:1].numpy(), gx, gy, [[3.5, 6.0]])
    assert dens.sum() * (g[1] - g[0]) ** 2 == pytest.approx(1.0, abs=3e-3)
    at = np.array([[float(y[0, 0])]]), np.array([[float(y[0, 1])]])
    assert math.log(gaussian.density(p[:1].numpy(), *at, [[3.5, 6.0]])[0, 0]) == pytest.approx(
        -float(gaussian.nll(p[:1], y[:1], torch.tensor([[3.5, 6.0]], dtype=torch.float64))[0]), rel=1e-9)


def test_axes_ellipses_hold_their_level_of_independent_t_draws():
    """The quadrature radius against 400,000 draws of two independent unit-variance t's; the bivariate t's
    radius of the same dof holds too few of them at 68% (the shared chi-square puts more mass at the
    centre of both axes at once)."""
    rng = np.random.default_rng(0)
    n = 400_000
    for va, vb in ((2.56, 2.56), (3.0, 6.0), (2.1, 9.0), (40.0, 40.0)):
        z = np.stack([rng.standard_t(va, n) * math.sqrt((va - 2) / va),
                      rng.standard_t(vb, n) * math.sqrt((vb - 2) / vb)], 1)
        d2 = (z ** 2).sum(1)
        dof = torch.tensor([[va, vb]], dtype=torch.float64)
        for level in (0.5, 0.68, 0.95, 0.99):
            r2 = float(gaussian.ellipse_radius2(level, dof)[0])
            assert np.mean(d2 <= r2) == pytest.approx(level, abs=0.003)
        if va == vb == 2.56:
            assert np.mean(d2 <= float(gaussian.ellipse_radius2(0.68, torch.tensor([va], dtype=torch.float64)))) < 0.66
    # far from 2 dof it is the Gaussian's chi-square radius
    assert float(gaussian.ellipse_radius2(0.68, torch.tensor([[1e6, 1e6]], dtype=torch.float64))[0]) == pytest.approx(
        -2 * math.log(0.32), rel=1e-4)
    # the metric uses it: 4 points at d2 = 1.2, 1.5, 6.2, 16 of a unit covariance; with dof (3, 3) the radii
    # are 1.258 / 6.350 (the bivariate t's of 3 dof 1.137 / 6.368: the first point outside its 68% ellipse)
    r68, r95 = (float(gaussian.ellipse_radius2(lv, torch.tensor([[3.0, 3.0]], dtype=torch.float64))[0])
                for lv in (0.68, 0.95))
    assert r68 == pytest.approx(1.2581, abs=1e-4) and r95 == pytest.approx(6.3503, abs=1e-4)
    assert float(gaussian.ellipse_radius2(0.68, torch.tensor([3.0], dtype=torch.float64))) < 1.2 < r68
    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=1)
    params = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64).expand(1, 4, 1, 5)
    fut = torch.tensor([[math.sqrt(1.2), 0.0], [0.0, math.sqrt(1.5)], [math.sqrt(6.2), 0.0], [0.0, 4.0]],
                       dtype=torch.float64).view(1, 4, 1, 2)
    covs = []
    for dof in (torch.tensor([[3.0, 3.0]], dtype=torch.float64), torch.tensor([3.0], dtype=torch.float64)):
        m = TrajectoryMetrics(spec)
        m.update(params[..., :2], fut, torch.ones(1, 4, 1, dtype=torch.bool), torch.tensor([0]), params, dof)
        covs.append(m.compute()["coverage"])
    assert covs[0]["0.68"] == pytest.approx([0.25]) and covs[0]["0.95"] == pytest.approx([0.75])
    assert covs[1]["0.68"] == pytest.approx([0.0]) and covs[1]["0.95"] == pytest.approx([0.75])


def test_coverage_per_axis_by_hand_and_on_draws_of_each_family():
    """``AxisCoverage``: each whitened axis inside its own interval. By hand with a unit covariance (Gaussian
    intervals 0.994 / 1.960): points (0.5, 0), (0, 1.5), (2.5, 0), (0, 0) put 3 of 4 along inside both
    intervals, 3 of 4 across inside the 68% one and 4 of 4 inside the 95% one. On draws of the Gaussian, the
    bivariate t and the independent-axes t (with a correlation) every axis holds its level."""
    from gstcn.evaluation.metrics import AxisCoverage

    p = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64).expand(1, 4, 1, 5)
    fut = torch.tensor([[0.5, 0.0], [0.0, 1.5], [2.5, 0.0], [0.0, 0.0]], dtype=torch.float64).view(1, 4, 1, 2)
    m = AxisCoverage(1)
    m.update(p, fut, torch.ones(1, 4, 1, dtype=torch.bool))
    np.testing.assert_allclose(m.compute()[..., 0].numpy(), [[0.75, 0.75], [0.75, 1.0]])
    p = torch.tensor([1.0, -2.0, 1.5, 0.4, 0.6], dtype=torch.float64).expand(1, 100_000, 2, 5).clone()
    for dof in (None, torch.tensor([2.6, 6.0], dtype=torch.float64),
                torch.tensor([[2.6, 8.0], [5.0, 2.3]], dtype=torch.float64)):
        fut = gaussian.draw(p, 1, torch.Generator().manual_seed(4), "point", dof)[0]
        m = AxisCoverage(2)
        m.update(p, fut, torch.ones(p.shape[:3], dtype=torch.bool), dof)
        np.testing.assert_allclose(m.compute().numpy(), np.array([0.68, 0.95])[:, None, None] * np.ones((2, 2, 2)),
                                   atol=0.006)


def test_axes_samples_keep_each_steps_mean_and_covariance_with_independent_axes():
    F = 4
    t = torch.arange(1, F + 1, dtype=torch.float64)
    p = torch.stack([4 * t, 0.1 * t * t, 0.3 * t, 0.1 + 0.05 * t, torch.linspace(-0.6, 0.7, F, dtype=torch.float64)],
                    -1).view(1, 1, F, 5)
    dof = torch.tensor([[5.0, 3.0], [6.0, 4.0], [8.0, 12.0], [20.0, 3.5]], dtype=torch.float64)
    n = 200_000
    for sampler in ("trajectory", "point"):
        s = gaussian.draw(p, n, torch.Generator().manual_seed(0), sampler, dof)[:, 0, 0]  # [n, F, 2]
        cov = gaussian.covariance(p)[0, 0]
        for k in range(F):
            sd = float(p[0, 0, k, 2:4].max())
            np.testing.assert_allclose(s[:, k].mean(0), p[0, 0, k, :2], atol=6 * sd / n ** 0.5)
            np.testing.assert_allclose(torch.cov(s[:, k].T), cov[k], rtol=0.05, atol=0.003)
            d2 = gaussian.mahalanobis2(p[0, 0, k].expand(n, 5), s[:, k])
            for level in (0.68, 0.95):
                inside = float((d2 <= gaussian.ellipse_radius2(level, dof)[k]).double().mean())
                assert inside == pytest.approx(level, abs=0.005)
            za, zb, _ = gaussian.whitened(p[0, 0, k].expand(n, 5), s[:, k])
            assert abs(spearmanr(za.abs(), zb.abs())[0]) < 0.02  # independent axes (a bivariate t: about 0.2)
            # each axis has its own t marginal: the share within 1 sd is the unit-variance t's
            for z, v in ((za, dof[k, 0]), (zb, dof[k, 1])):
                want = 2 * t_dist.cdf(1 / math.sqrt((v - 2) / v), float(v)) - 1
                assert float((z.abs() <= 1).double().mean()) == pytest.approx(want, abs=0.005)
    s = gaussian.draw(p, n, torch.Generator().manual_seed(0), "trajectory", dof)[:, 0, 0]
    z = (s[..., 0] - p[0, 0, :, 0]) / p[0, 0, :, 2]
    assert torch.corrcoef(z[:, [0, 1]].T)[0, 1] > 0.9  # a trajectory's steps co-move


@pytest.fixture(scope="module")
def axes_run(tmp_path_factory):
    """Two epochs of GSTCN with --distribution student-t-axes on 40 s of synthetic traffic."""
    return two_epoch_run(tmp_path_factory.mktemp("axes"), "student-t-axes")


def test_axes_dof_are_learned_and_travel_to_evaluate_predict_export_and_online(axes_run, tmp_path, capsys):
    from gstcn.deploy.export import OnnxPredictor, available, load_torchscript, optimize
    from gstcn.deploy.online import OnlinePredictor
    from gstcn.models.checkpoint import load_model
    from gstcn.models.ensemble import Ensemble
    from gstcn.models.registry import build_model

    d, npz, ck = axes_run
    assert json.loads((d / "run" / "config.json").read_text())["model"]["distribution"] == "student-t-axes"
    model = load_model(ck)
    dof = gaussian.fixed_dof(model)
    assert dof.shape == (25, 2) and (dof > 2).all() and not torch.allclose(dof[:, 0], dof[:, 1])
    assert main(["evaluate", "--checkpoint", str(ck), "--data", str(npz), "--samples", "0", "--no-cv",
                 "--out", str(d / "ev")]) == 0
    g = json.loads((d / "ev.json").read_text())["results"]["GSTCN"]["mean"]
    np.testing.assert_allclose(g["dof"], dof[[4, 9, 14, 19, 24]].numpy(), rtol=1e-6)
    axes = g["coverage_axes"]["0.68"]  # per whitened axis, beside the ellipses (and its own CSV file)
    assert set(axes) == {"along", "across"} and all(0 <= v <= 1 for v in axes["along"] + axes["across"])
    assert set(pd.read_csv(d / "ev-calibration-axes.csv")["axis"]) == {"along", "across"}
    assert "Per axis of the error whitened" in capsys.readouterr().out
    # the report's coverage is the axes family's (recomputed here from the model's outputs and radii)
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset

    ds = SceneDataset.load(npz)
    inside = n = 0
    r68 = gaussian.ellipse_radius2(0.68, dof)
    with torch.no_grad():
        for b in scene_loader(ds, ds.indices("test"), 128):
            d2 = gaussian.mahalanobis2(model(*b.inputs).double(), b.fut.double())
            inside += ((d2 <= r68) & b.fut_mask)[..., 4].sum()
            n += b.fut_mask[..., 4].sum()
    assert g["coverage"]["0.68"][0] == pytest.approx(float(inside / n))
    assert main(["predict", "--checkpoint", str(ck), "--data", str(npz), "--out", str(d / "p.csv"),
                 "--samples", "1"]) == 0
    p = pd.read_csv(d / "p.csv")
    assert "dof" not in p.columns
    first = p[p["sample"] == 0].groupby("step")[["dof_along", "dof_across"]].first().to_numpy()
    np.testing.assert_allclose(first, dof.numpy(), rtol=1e-6)
    assert main(["export", "--checkpoint", str(ck), "--out", str(d / "m.onnx")]) == 0
    assert main(["export", "--checkpoint", str(ck), "--format", "torchscript", "--out", str(d / "m.pt")]) == 0
    paths = [optimize(model, b) for b in ("fused", "torchscript") if available(b)[0]]
    for pred in [OnnxPredictor(d / "m.onnx"), load_torchscript(d / "m.pt")] + paths:
        np.testing.assert_allclose(gaussian.fixed_dof(pred).numpy(), dof.numpy(), rtol=1e-6)
    online = OnlinePredictor(model)
    for k in range(16):
        out = online.update(k * 0.2, [1, 2], [(20 * k * 0.2, 1.8), (30 + 22 * k * 0.2, 5.5)])
    np.testing.assert_allclose(out.dof, dof.numpy(), rtol=1e-6)
    # an ensemble of such models averages the pairs; mixing the two t families is refused
    np.testing.assert_allclose(gaussian.fixed_dof(Ensemble([model, model])).numpy(), dof.numpy(), rtol=1e-12)
    with pytest.raises(ValueError, match="mix the bivariate Student-t and the independent-axes"):
        gaussian.dof_of(Ensemble([model, build_model("gstcn", {"distribution": "student-t"})]))
    # --init-from between the two t families is refused with the reason
    from gstcn.training.train import _load_init_weights

    with pytest.raises(ValueError, match=r"shape \(25,\), this model's \(25, 2\)"):
        _load_init_weights(build_model("gstcn", {"distribution": "student-t-axes"}),
                           build_model("gstcn", {"distribution": "student-t"}).state_dict(), tmp_path / "t.ckpt")
    # calibrate refits the bivariate t's dof only
    capsys.readouterr()
    assert main(["calibrate", "--checkpoint", str(ck), "--data", str(npz), "--out", str(tmp_path / "c.ckpt")]) == 2
    assert "independent-axes" in capsys.readouterr().err


def test_a_flattened_per_vehicle_dof_is_refused_not_read_as_axis_pairs():
    """[F, 2] is the independent-axes family, [F] and [B, N, F] the bivariate t; [vehicles, F] (a per-vehicle
    dof flattened) has the axes family's ndim and is refused by shape instead of read as pairs."""
    f = 25
    assert gaussian.is_axes(torch.full((f, 2), 3.0)) and not gaussian.is_axes(torch.full((f,), 3.0))
    assert not gaussian.is_axes(torch.full((2, 4, f), 3.0)) and not gaussian.is_axes(None)
    with pytest.raises(ValueError, match="must not be flattened"):
        gaussian.is_axes(torch.full((8, f), 3.0))
    params = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0]).expand(8, f, 5)
    with pytest.raises(ValueError, match="shape \\(8, 25\\)"):
        gaussian.nll(params, torch.zeros(8, f, 2), torch.full((8, f), 3.0))
