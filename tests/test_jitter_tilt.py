"""The jitter tilt (models.common.JitterTilt): the near horizons' covariance scaled by each vehicle's history
jitter, fitted by ``gstcn calibrate --held-out`` and applied by every path that predicts."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import weaving_tracks
from gstcn.deploy.export import (
    BACKENDS,
    MEAN_TOLERANCE,
    REDUCED_TOLERANCE,
    OnnxPredictor,
    available,
    example_inputs,
    export_onnx,
    export_torchscript,
    load_torchscript,
    optimize,
)
from gstcn.deploy.online import OnlinePredictor
from gstcn.models.common import JITTER_MIN, history_jitter, tilt_of
from gstcn.models.gstcn import GSTCN
from gstcn.spec import spec_of
from gstcn.training.calibrate import fit_tilt

SLOPE = [0.4, 0.3, 0.2, 0.1]  # at the first four steps; 0 after
LOG_REF = math.log(0.03)


@pytest.fixture(scope="module")
def pair():
    """(a GSTCN, the same network with a jitter tilt set)."""
    torch.manual_seed(0)
    plain = GSTCN().eval()
    tilted = GSTCN().eval()
    tilted.load_state_dict(plain.state_dict())
    tilted.jitter_tilt.set(SLOPE + [0.0] * (plain.cfg.fut_steps - len(SLOPE)), LOG_REF)
    return plain, tilted


def test_history_jitter_is_the_median_second_difference_over_observed_triples():
    hist = torch.zeros(1, 4, 6, 2)
    hist[0, 0, :, 0] = torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])  # straight at constant speed: 0 -> clipped
    hist[0, 1, :, 1] = torch.tensor([0.0, 0.1, 0.0, 0.3, 0.0, 0.0])  # |d2|: 0.2, 0.4, 0.6, 0.3
    mask = torch.ones(1, 4, 6, dtype=torch.bool)
    mask[0, 2, :] = torch.tensor([True, True, False, True, True, False])  # no three in a row
    hist[0, 3, :, 0] = torch.tensor([0.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    mask[0, 3, 4:] = False  # triples centred at 1, 2: |d2| 0.5, 1.0 (the one at 3 needs t=4)
    j = history_jitter(hist, mask)[0]
    assert j[0] == pytest.approx(JITTER_MIN)
    assert j[1] == pytest.approx(0.3)  # the lower middle of 0.2, 0.3, 0.4, 0.6 (as torch.nanmedian)
    assert torch.isnan(j[2])
    assert j[3] == pytest.approx(0.5)
    assert torch.isnan(history_jitter(hist[:, :, :2], mask[:, :, :2])).all()  # two points: no second difference


def test_the_numpy_jitter_of_the_deployed_paths_is_the_models():
    """``history_jitter_np`` (the deployed paths' post-step, no torch operator) equals ``history_jitter``
    (the model's, traced into exported graphs), masks and vehicles without a jitter included."""
    from gstcn.models.common import history_jitter_np

    hist, hm, _ = example_inputs(30, 3, seed=7)
    g = torch.Generator().manual_seed(0)
    hm &= torch.rand(hm.shape, generator=g) > 0.3
    want = history_jitter(hist, hm).numpy()
    got = history_jitter_np(hist.numpy(), hm.numpy())
    assert np.isnan(want).any() and not np.isnan(want).all()
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7, equal_nan=True)


def test_the_tilt_scales_both_sigmas_at_its_steps_and_nothing_else(pair):
    plain, tilted = pair
    hist, hm, vm = example_inputs(12, 2, seed=4)
    hm[0, 3, :] = False
    hm[0, 3, -1] = True  # seen at t0 only: no jitter, no tilt
    with torch.no_grad():
        a, b = plain(hist, hm, vm), tilted(hist, hm, vm)
    j = history_jitter(hist, hm)
    want = torch.stack([(j / math.exp(LOG_REF)) ** s for s in SLOPE], -1)  # [B, N, 4]
    ok = ~torch.isnan(j)
    for axis in (2, 3):
        ratio = b[..., axis] / a[..., axis]
        torch.testing.assert_close(ratio[..., :4][ok], want[ok].float(), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(ratio[..., 4:], torch.ones_like(ratio[..., 4:]))
        torch.testing.assert_close(ratio[0, 3], torch.ones_like(ratio[0, 3]))
    torch.testing.assert_close(b[..., [0, 1, 4]], a[..., [0, 1, 4]])
    assert (want[ok] != 1).any()  # the case is not trivial


def test_the_literal_reference_forward_applies_a_models_tilt(pair):
    from gstcn.models.reference import reference_forward

    _, tilted = pair
    x = example_inputs(6, 1, spec_of(tilted), seed=8)
    with torch.no_grad():
        torch.testing.assert_close(reference_forward(tilted, *x), tilted(*x), rtol=1e-4, atol=1e-4)


def test_a_checkpoint_without_a_tilt_loads_as_none_and_a_set_one_round_trips(pair):
    plain, tilted = pair
    old = {k: v for k, v in plain.state_dict().items() if not k.startswith("jitter_tilt.")}
    m = GSTCN()
    m.load_state_dict(old)  # written before the tilt existed: strict loading still works
    assert tilt_of(m) is None and not m.jitter_tilt.active
    m.load_state_dict(tilted.state_dict())
    assert tilt_of(m) is not None
    torch.testing.assert_close(m.jitter_tilt.slope[:4], torch.tensor(SLOPE))


def test_fit_tilt_recovers_the_slope_and_dof_of_errors_drawn_with_them():
    """Errors drawn from bivariate t's (dof 4) whose covariance is (j / j_ref)^(2 c) times the predicted one
    (the identity here, so d2 = |e|^2): the fit gives back c at the tilted steps and the dof at every step."""
    rng = np.random.default_rng(0)
    n, F, c, v = 20000, 3, 0.25, 4.0
    j = np.exp(rng.normal(math.log(0.03), 0.8, n))
    j[:50] = np.nan  # vehicles without a jitter: factor 1
    scale = np.where(np.isnan(j), 1.0, (j / 0.03) ** c)
    d2 = np.empty((n, F))
    for h in range(F):
        z = rng.standard_normal((n, 2)) * np.sqrt((v - 2) / v)  # t with covariance I: normal / sqrt(chi2 / v)
        e = z / np.sqrt(rng.chisquare(v, n) / v)[:, None] * scale[:, None]
        d2[:, h] = (e ** 2).sum(1)
    d2[rng.random((n, F)) < 0.1] = np.nan  # points without truth
    dof, slope, log_ref = fit_tilt(d2, j, steps=2)
    assert log_ref == pytest.approx(np.mean(np.log(j[~np.isnan(j)])))
    assert slope[:2] == pytest.approx([c, c], abs=0.03) and slope[2] == 0
    # the two steps' slopes are read relative to j_ref = the pool's geometric mean, here about 0.03 already
    assert dof[:2] == pytest.approx([v, v], rel=0.1)
    assert dof[2] < v  # the untilted step's dof take the spread of scales as heavier tails


def _floats(backend):
    return backend not in REDUCED_TOLERANCE


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "eager"])
def test_every_deployed_path_gives_the_tilted_eager_prediction(pair, backend):
    """A path that runs the model's forward (torchscript, compile) has the tilt in its graph; those that
    assemble the output from its stages (onnxruntime, the fused kernels, bf16) apply it after: each gives
    eager's tilted sigmas (to its stated tolerance for the reduced-precision ones)."""
    plain, tilted = pair
    ok, why = available(backend)
    if not ok:
        pytest.skip(f"{backend}: {why}")
    x = example_inputs(20, 2, spec_of(tilted), seed=5)
    fast = optimize(tilted, backend, threads=2)
    with torch.no_grad():
        want, untilted, got = tilted(*x), plain(*x), fast(*x)
    tol = MEAN_TOLERANCE if _floats(backend) else REDUCED_TOLERANCE[backend]
    assert (got[..., :2] - want[..., :2]).abs().max() < tol
    rel = (got[..., 2:4] / want[..., 2:4] - 1).abs()
    if _floats(backend):
        assert rel.max() < 1e-4
        assert (got[..., 2:4] / untilted[..., 2:4] - 1).abs().max() > 100 * rel.max()  # the tilt is there
    else:  # reduced precision: nearer the tilted sigmas than the untilted ones at the tilted steps
        off = (untilted[..., :4, 2:4] / want[..., :4, 2:4] - 1).abs()
        assert rel.max() < 0.5 and rel[..., :4, :].median() < off.median() / 2


def test_exported_files_carry_the_tilt(pair, tmp_path):
    """An ONNX file has it as its graph's last nodes (a bare onnxruntime session gives the tilted params) and
    in its metadata (OnnxPredictor applies it to the stages it cuts the file into); a TorchScript file in its
    traced graph."""
    _, tilted = pair
    x = example_inputs(15, 2, spec_of(tilted), seed=6)
    with torch.no_grad():
        want = tilted(*x)
    onnx_file = export_onnx(tilted, tmp_path / "t.onnx")
    import onnxruntime as ort  # any ONNX consumer: the graph's own params are the tilted ones

    raw = ort.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    got = raw.run(None, {"hist": x[0].numpy(), "hist_mask": x[1].numpy(), "veh_mask": x[2].numpy()})[0]
    torch.testing.assert_close(torch.from_numpy(got), want, rtol=1e-4, atol=MEAN_TOLERANCE)
    for workers in (1, 2):
        got = OnnxPredictor(onnx_file, threads=1, workers=workers)(*x)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=MEAN_TOLERANCE)
    got = load_torchscript(export_torchscript(tilted, tmp_path / "t.pt"))(*x)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("backend", ["eager", "onnx-parallel"])
def test_the_online_scene_mode_applies_the_tilt_to_each_centre(pair, backend):
    """The online predictor's scene mode puts each centre alone through the per-vehicle stage (eager,
    onnx-parallel): the tilt is applied there too, so its covariances are those of the same replay through
    the whole pass of the model (onnx, one session), and not the untilted model's."""
    plain, tilted = pair
    for b in (backend, "onnx"):
        ok, why = available(b)
        if not ok:
            pytest.skip(f"{b}: {why}")
    preds = {"stages": OnlinePredictor(optimize(tilted, backend, threads=2)),
             "whole": OnlinePredictor(optimize(tilted, "onnx", threads=1)), "plain": OnlinePredictor(plain)}
    df = weaving_tracks(seconds=12, n_lanes=4, per_lane=6)
    for f in 2 * np.arange(16):
        g = df[df["frame"] == f]
        outs = {k: p.update(f * 0.1, g["vehicle_id"].to_numpy(), g[["lon", "lat"]].to_numpy(),
                            lanes=g["lane"].to_numpy()) for k, p in preds.items()}
    assert np.allclose(outs["stages"].cov, outs["whole"].cov, rtol=1e-3, atol=1e-6)
    assert not np.allclose(outs["stages"].cov[:, :4], outs["plain"].cov[:, :4], rtol=1e-2)
    np.testing.assert_allclose(outs["stages"].cov[:, 4:], outs["plain"].cov[:, 4:], rtol=1e-3, atol=1e-6)


def test_init_from_a_calibrated_checkpoint_leaves_its_tilt_out(pair, capsys):
    """``--init-from`` a calibrated checkpoint: the tilt was fitted to that network's errors, so the new run
    trains and validates without it (and says so)."""
    from pathlib import Path

    from gstcn.training.train import _load_init_weights

    _, tilted = pair
    m = GSTCN()
    _load_init_weights(m, tilted.state_dict(), Path("cal.ckpt"))
    assert tilt_of(m) is None and (m.jitter_tilt.slope == 0).all()
    assert "its jitter tilt is left out" in capsys.readouterr().err
    torch.testing.assert_close(m.head.weight, tilted.head.weight)


def test_gstcn_export_checks_the_sigmas_too(pair, tmp_path, capsys, monkeypatch):
    """``gstcn export`` compares the file's sigmas with eager's as well as its means, so an export that lost
    the tilt fails (here one whose metadata-less cut is forced by dropping the tilt from the graph)."""
    from gstcn.cli import main
    from gstcn.deploy import export
    from gstcn.models import checkpoint

    _, tilted = pair
    monkeypatch.setattr(tilted, "spec", spec_of(tilted), raising=False)  # as load_model gives it
    monkeypatch.setattr(checkpoint, "load_model", lambda c: tilted)
    assert main(["export", "--checkpoint", "x.ckpt", "--format", "onnx", "--out", str(tmp_path / "a.onnx")]) == 0
    assert "of the sigmas" in capsys.readouterr().out
    monkeypatch.setattr(export, "_append_tilt", lambda *a: None)  # a file without the tilt in its graph
    assert main(["export", "--checkpoint", "x.ckpt", "--format", "onnx", "--out", str(tmp_path / "b.onnx")]) == 1
    assert "OUTSIDE" in capsys.readouterr().out


def test_bench_stage_times_give_a_tilted_models_post_step_a_column_of_its_own(pair):
    """``gstcn bench infer``'s per-stage table: the two stages do not hold the tilt, so a calibrated model's
    rows time it apart (eager in torch, a deployed path as its NumPy post-step); an untilted model has none."""
    from gstcn.bench.infer import compute_floor, format_infer, stage_times

    plain, tilted = pair
    floor = compute_floor(plain, 120, 1)
    ok = available("fused")[0]
    for model, want in ((plain, False), (tilted, True)):
        paths = [("GSTCN eager", "eager", model)]
        if ok:
            paths.append(("GSTCN fused", "fused", optimize(model, "fused", threads=1)))
        rows = stage_times(model, paths, floor, repeats=3, warmup=1)
        assert [r["kind"] for r in rows] == [p[1] for p in paths]
        for r in rows:
            assert (r["tilt_ms"] is not None) == want
            if want:
                assert 0 < r["tilt_ms"] < 1e3
        table = format_infer({"machine": {}, "device": "cpu", "rows": [], "stages": rows})
        assert ("jitter tilt ms" in table) == want


def test_a_tilt_written_into_its_buffers_in_place_is_applied(pair):
    """``set`` is the documented way; a write into the buffers (a researcher's ``slope[:4] = ...``) must not
    leave the model predicting untilted (``active`` read once, at construction, was stale then)."""
    plain, tilted = pair
    m = GSTCN().eval()
    m.load_state_dict(plain.state_dict())
    x = example_inputs(6, 1, spec_of(m), seed=2)
    with torch.no_grad():
        m.jitter_tilt.slope[: len(SLOPE)] = torch.tensor(SLOPE)
        m.jitter_tilt.log_ref.fill_(LOG_REF)
        torch.testing.assert_close(m(*x), tilted(*x))
        assert tilt_of(m) is not None
        np.testing.assert_allclose(m.jitter_tilt.values()[0][: len(SLOPE)], SLOPE)
        m.jitter_tilt.log_ref.fill_(LOG_REF + 1)  # the reference alone: j / j_ref smaller by e
        f = (m(*x)[..., : len(SLOPE), 2:4] / tilted(*x)[..., : len(SLOPE), 2:4]).log()
        torch.testing.assert_close(f, -torch.tensor(SLOPE)[:, None].expand_as(f), rtol=1e-4, atol=1e-4)
        m.jitter_tilt.slope.zero_()  # and back: untilted again
        torch.testing.assert_close(m(*x), plain(*x))
        assert tilt_of(m) is None
