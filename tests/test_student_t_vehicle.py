"""The Student-t with degrees of freedom per vehicle and step (``--distribution student-t-vehicle``, GSTCN
only): the t functions of ``gaussian.py`` taking a dof per point (NLL, ellipses, samples), the model's
offsets starting at zero (so it starts as the per-step t), and the dof travelling from training into
evaluate and predict per vehicle; every path that reads one set of dof per model refuses it by name."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from conftest import random_params as _params
from conftest import two_epoch_run
from gstcn import gaussian
from gstcn.cli import main
from gstcn.errors import ConfigError
from gstcn.evaluation.metrics import TrajectoryMetrics
from gstcn.models.registry import build_model
from gstcn.spec import SceneSpec


def test_per_point_dof_give_each_point_its_own_t_nll_ellipse_and_samples():
    p = _params(30).view(3, 2, 5, 5)  # [B, N, F, 5]
    y = torch.randn(3, 2, 5, 2, generator=torch.Generator().manual_seed(3)).double() * 3
    dof = 2.2 + torch.rand(3, 2, 5, generator=torch.Generator().manual_seed(4)).double() * 20
    # NLL: each point's is that of the t with its own dof, as if it were the only point ([F] of length 1)
    got = gaussian.nll(p, y, dof)
    for i in np.ndindex(3, 2, 5):
        one = gaussian.nll(p[i][None], y[i][None], dof[i].reshape(1))
        assert got[i] == pytest.approx(float(one[0]), rel=1e-12)
    # coverage by hand: per level and point the radius of that point's t
    fut = torch.zeros(3, 2, 5, 2, dtype=torch.float64)
    r2 = gaussian.ellipse_radius2(0.68, dof)
    d2 = gaussian.mahalanobis2(p, fut)
    want = ((d2 <= r2).double().sum((0, 1)) / 6).numpy()
    m = TrajectoryMetrics(SceneSpec(hz=5.0, hist_steps=16, fut_steps=5), levels=(0.68, 0.95))
    m.update(p[..., :2], fut, torch.ones(3, 2, 5, dtype=torch.bool), torch.zeros(3, dtype=torch.long), p, dof)
    np.testing.assert_allclose(m.coverage.compute()[0].numpy(), want, rtol=1e-12)
    # samples: two vehicles of one mean and covariance, one with light tails, one with heavy ones; each
    # keeps the mean and covariance and holds its own t's 68% in that t's ellipse
    q = _params(1, seed=5).view(1, 1, 1, 5).expand(1, 2, 4, 5).contiguous()
    v = torch.tensor([[[30.0] * 4, [2.5] * 4]], dtype=torch.float64)
    n = 60_000
    s = gaussian.draw(q, n, torch.Generator().manual_seed(0), "trajectory", v)  # [n, 1, 2, 4, 2]
    cov = gaussian.covariance(q)[0, 0, 0]
    for j in range(2):
        x = s[:, 0, j, 2]
        scale = float(cov.diag().max().sqrt())
        np.testing.assert_allclose(x.mean(0).numpy(), q[0, j, 2, :2].numpy(), atol=0.05 * scale)
        np.testing.assert_allclose(torch.cov(x.T).numpy(), cov.numpy(), rtol=0.15, atol=0.02)
        d2 = gaussian.mahalanobis2(q[0, j, 2].expand(n, 5), x)
        inside = (d2 <= gaussian.ellipse_radius2(0.68, v[0, j, 2])).double().mean()
        assert float(inside) == pytest.approx(0.68, abs=0.01)
    heavy, light = (gaussian.mahalanobis2(q[0, j, 2].expand(n, 5), s[:, 0, j, 2]) for j in (1, 0))
    assert float(heavy.quantile(0.999)) > 1.5 * float(light.quantile(0.999))  # the heavy tail is there


def test_a_new_per_vehicle_model_is_the_per_step_t_and_only_gstcn_without_maneuvers_takes_it():
    torch.manual_seed(0)
    m = build_model("gstcn", {"distribution": "student-t-vehicle"}).eval()
    ref = build_model("gstcn", {"distribution": "student-t"}).eval()
    ref.load_state_dict({k: w for k, w in m.state_dict().items() if not k.startswith("dof_head.")})
    hist = torch.randn(2, 4, 16, 2).cumsum(2)
    masks = torch.ones(2, 4, 16, dtype=torch.bool), torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad():
        params, dof = gaussian.predict_with_dof(m, hist, *masks)
        assert params.shape == (2, 4, 25, 5) and dof.shape == (2, 4, 25)
        torch.testing.assert_close(params, ref(hist, *masks))
        torch.testing.assert_close(m(hist, *masks), params)
        torch.testing.assert_close(dof, ref.dof().expand(2, 4, 25))  # zero offsets: the per-step dof
    assert gaussian.per_vehicle_dof(m) and not gaussian.per_vehicle_dof(ref)
    with pytest.raises(ConfigError, match="per vehicle and step"):
        gaussian.dof_of(m)
    for arch in ("vlstm", "cslstm"):
        with pytest.raises(ConfigError, match="GSTCN's"):
            build_model(arch, {"distribution": "student-t-vehicle"})
    with pytest.raises(ValueError, match="not with --maneuvers"):
        build_model("gstcn", {"distribution": "student-t-vehicle", "use_maneuvers": True})


def test_init_from_a_per_step_t_starts_a_per_vehicle_run_as_that_t(tmp_path, capsys):
    from gstcn.training.train import _load_init_weights

    torch.manual_seed(1)
    t = build_model("gstcn", {"distribution": "student-t"})
    with torch.no_grad():
        t.student_dof.raw.add_(torch.linspace(-1, 1, 25))  # dof unlike the initial ones
    v = build_model("gstcn", {"distribution": "student-t-vehicle"})  # its offsets built at zero
    _load_init_weights(v, t.state_dict(), tmp_path / "t.ckpt")
    assert "per-vehicle dof offsets start at zero" in capsys.readouterr().err
    hist = torch.randn(2, 3, 16, 2).cumsum(2)
    masks = torch.ones(2, 3, 16, dtype=torch.bool), torch.ones(2, 3, dtype=torch.bool)
    with torch.no_grad():
        params, dof = gaussian.predict_with_dof(v.eval(), hist, *masks)
        torch.testing.assert_close(params, t.eval()(hist, *masks))
        torch.testing.assert_close(dof, t.dof().expand(2, 3, 25))  # the checkpoint's per-step dof, per vehicle
    with pytest.raises(ValueError, match="unexpected.*dof_head"):  # the other way round: its offsets would be lost
        _load_init_weights(build_model("gstcn", {"distribution": "student-t"}), v.state_dict(), tmp_path / "v.ckpt")


@pytest.fixture(scope="module")
def vehicle_run(tmp_path_factory):
    """Two epochs of GSTCN with --distribution student-t-vehicle on 40 s of synthetic traffic."""
    return two_epoch_run(tmp_path_factory.mktemp("vehicle"), "student-t-vehicle", lr=0.002)


def test_per_vehicle_dof_are_learned_and_reach_evaluate_and_predict_and_the_rest_refuse(vehicle_run, capsys):
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset
    from gstcn.deploy.export import optimize
    from gstcn.deploy.online import OnlinePredictor
    from gstcn.evaluation.figures import plot_scene
    from gstcn.models.checkpoint import load_model
    from gstcn.models.ensemble import Ensemble

    d, npz, ck = vehicle_run
    assert json.loads((d / "run" / "config.json").read_text())["model"]["distribution"] == "student-t-vehicle"
    model = load_model(ck).eval()
    ds = SceneDataset.load(npz)
    b = next(iter(scene_loader(ds, ds.indices("test"), 512)))
    assert len(b) == len(ds.indices("test"))  # the whole test split, as evaluate scores it
    with torch.no_grad():
        params, dof = gaussian.predict_with_dof(model, *b.inputs)
    v = dof[b.veh_mask]  # [vehicles, F]
    assert (v > 2).all() and float(model.dof_head.weight.detach().abs().max()) > 0  # the offsets were learned
    assert float(v.std(0).max()) > 1e-3  # and differ between vehicles
    assert main(["evaluate", "--checkpoint", str(ck), "--data", str(npz), "--samples", "3", "--no-cv",
                 "--out", str(d / "ev")]) == 0
    g = json.loads((d / "ev.json").read_text())["results"]["GSTCN"]
    spread = g["mean"]["dof_per_vehicle"]
    h = [4, 9, 14, 19, 24]
    seen = [dof[..., s][b.veh_mask].numpy() for s in h]  # (every vehicle here has a truth at every horizon)
    np.testing.assert_allclose(spread["median"], [np.median(x) for x in seen], rtol=1e-6)
    for key, q in (("p10", 10), ("p90", 90)):
        np.testing.assert_allclose(spread[key], [np.percentile(x, q) for x in seen], rtol=1e-6)
    # at each horizon over the vehicles with a true position there, the ones its calibration scores: with the
    # odd vehicles' futures cut after 2 s, the later horizons' percentiles are of the even ones only
    from gstcn.evaluation.evaluate import evaluate_predictor

    def cut(g):
        m = g["fut_mask"].copy()
        m[:, 1::2, 10:] = False
        return g | {"fut_mask": m}
    cut_rep = evaluate_predictor(model, ds, ds.indices("test"), k=0, transform=cut)["mean"]["dof_per_vehicle"]
    even = (torch.arange(b.veh_mask.shape[1]) % 2 == 0)[None, :] & b.veh_mask
    for j, s in enumerate(h):
        who = b.veh_mask if s < 10 else even
        assert cut_rep["median"][j] == pytest.approx(float(np.median(dof[..., s][who].numpy())), rel=1e-6)
    # the report's NLL is the per-vehicle t's, told apart from that of the per-step base t's
    def mean_nll(d):
        per_point = gaussian.nll(params.double(), b.fut.double(), d.detach().double())
        return float((per_point * b.fut_mask).sum() / b.fut_mask.sum())
    nll_vehicle, nll_base = mean_nll(dof), mean_nll(model.student_dof())
    assert abs(g["mean"]["nll"] - nll_vehicle) < 0.1 * abs(nll_vehicle - nll_base)
    # the report's coverage is the per-vehicle t's (recomputed here from the model's outputs)
    d2 = gaussian.mahalanobis2(params.double(), b.fut.double())
    inside = (d2 <= gaussian.ellipse_radius2(0.68, dof.double())) & b.fut_mask
    assert g["mean"]["coverage"]["0.68"][0] == pytest.approx(float(inside[..., 4].sum() / b.fut_mask[..., 4].sum()))
    assert len(g["best_of_3"]["rmse"]) == 5
    # predict: each vehicle's own dof per row
    assert main(["predict", "--checkpoint", str(ck), "--data", str(npz), "--out", str(d / "p.csv"),
                 "--samples", "1"]) == 0
    p = pd.read_csv(d / "p.csv")
    means = p[p["sample"] == 0]
    assert means["dof"].notna().all() and means.groupby("step")["dof"].nunique().max() > 1
    first = means[means["scene"] == int(b.scene[0])]
    row = first[first["vehicle_id"] == int(ds.trk_vid[b.track[0, 0]])].sort_values("step")
    np.testing.assert_allclose(row["dof"].to_numpy(), dof[0, 0].numpy(), rtol=1e-5)
    # the paths that carry one set of dof per model refuse it by name rather than drop its tails
    capsys.readouterr()
    assert main(["export", "--checkpoint", str(ck), "--out", str(d / "m.onnx")]) == 2
    assert "student-t-vehicle" in capsys.readouterr().err and not (d / "m.onnx").exists()
    assert main(["calibrate", "--checkpoint", str(ck), "--data", str(npz), "--out", str(d / "c.ckpt")]) == 2
    assert "student-t-vehicle" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(ck), "--data", str(npz), "--adapt-spread", "--samples", "0",
                 "--no-cv", "--out", str(d / "ad")]) == 2
    assert "student-t-vehicle" in capsys.readouterr().err and not (d / "ad.json").exists()
    for make in (lambda: OnlinePredictor(model), lambda: gaussian.dof_of(Ensemble([model, model])),
                 lambda: optimize(model, "torchscript"), lambda: plot_scene(model, ds, int(b.scene[0]), d / "s.png"),
                 # refused for its dof before the backend's availability (no AMX on most CPUs: not "unavailable")
                 lambda: optimize(model, "fused-amx"), lambda: optimize(model, "eager-bf16")):
        with pytest.raises(ConfigError, match="student-t-vehicle"):
            make()


def test_predict_arrays_returns_the_dof_each_point_is_read_with(vehicle_run, tiny_checkpoint):
    """``predict_arrays(..., return_dof=True)``: a per-vehicle t's own dof per vehicle and step (those of
    ``forward_dof``), a Gaussian's None; without it the two arrays as before."""
    from gstcn.data.batching import scene_loader
    from gstcn.data.scenes import SceneDataset
    from gstcn.models.checkpoint import load_model
    from gstcn.predict import predict_arrays

    d, npz, ck = vehicle_run
    model = load_model(ck).eval()
    ds = SceneDataset.load(npz)
    b = next(iter(scene_loader(ds, ds.indices("test")[:1], 1)))
    n = int(b.veh_mask[0].sum())
    hist = b.hist[0, :n].numpy().copy()
    hist[~b.hist_mask[0, :n].numpy()] = np.nan
    mean, cov, dof = predict_arrays(model, hist, centre=int(b.centre[0]), return_dof=True)
    with torch.no_grad():
        want = gaussian.predict_with_dof(model, *b.inputs)[1][0, :n].double().numpy()
    assert dof.shape == mean.shape[:2] and float(np.ptp(dof)) > 0
    np.testing.assert_allclose(dof, want, rtol=1e-5)  # the scene's own frame: the same inputs as the batch's
    assert len(predict_arrays(model, hist, centre=int(b.centre[0]))) == 2
    g = load_model(tiny_checkpoint).eval()
    assert predict_arrays(g, hist, centre=int(b.centre[0]), return_dof=True)[2] is None
