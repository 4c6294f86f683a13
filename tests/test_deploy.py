"""Optimised / exported inference paths and the online predictor."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import synthetic_tracks, weaving_tracks
from gstcn.data.batching import collate_scenes
from gstcn.data.scenes import SceneConfig, build_scenes
from gstcn.data.tracks import SourceTransform, Tracks
from gstcn.deploy.export import (
    MEAN_TOLERANCE,
    OnnxPredictor,
    example_inputs,
    export_onnx,
    export_torchscript,
    load_torchscript,
    max_mean_difference,
    optimize,
)
from gstcn.deploy.online import OnlinePredictor
from gstcn.errors import ConfigError
from gstcn.models.gstcn import GSTCN, GSTCNConfig
from gstcn.models.reference import reference_forward
from gstcn.spec import spec_of


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = GSTCN().eval()
    for p in m.parameters():  # larger weights than at init, so that differences would show
        p.data.mul_(1.5)
    return m


@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(adjacency="distance", gcn_layers=2),
                                 GSTCNConfig(use_tde=False, adjacency="ones"), GSTCNConfig(use_gru=False),
                                 GSTCNConfig(inputs="both", observed_input=True, base_velocity="own-or-neighbours"),
                                 GSTCNConfig(graph="front-rear", gcn_layers=2, observed_input=True)])
def test_vectorised_forward_equals_the_literal_reference(cfg):
    torch.manual_seed(1)
    m = GSTCN(cfg).double().eval()
    hist, hm, vm = example_inputs(9, 2, seed=3)
    hist = hist.double()
    hm[0, 2, :5] = False  # a vehicle entering during the history
    hm[1, 3, :-1] = False  # one seen at t0 only (its neighbours' velocity with base_velocity own-or-neighbours)
    hm[1, 4, -3:-1] = False  # one whose two points before t0 are missing
    vm[1, 6:] = False  # padding
    with torch.no_grad():
        assert torch.allclose(m(hist, hm, vm), reference_forward(m, hist, hm, vm), atol=1e-10)


def test_onnx_file_of_a_model_with_every_input_option_matches_eager(tmp_path):
    torch.manual_seed(2)
    m = GSTCN(GSTCNConfig(inputs="both", observed_input=True, base_velocity="own-or-neighbours")).eval()
    ort = OnnxPredictor(export_onnx(m, tmp_path / "both.onnx"), threads=1)
    assert max_mean_difference(m, ort, sizes=(1, 37)) <= MEAN_TOLERANCE
    x = example_inputs(20, 2, seed=4)
    x[1][0, 3, :9] = False  # a vehicle first seen 7 points before t0: the observed channel in ONNX too
    x[1][1, 4, :15] = False  # one seen at t0 only: its neighbours' velocity
    with torch.no_grad():
        assert np.abs(ort(*(t.numpy() for t in x)) - m(*x).numpy()).max() <= 1e-4


def test_torchscript_file_matches_eager(model, tmp_path):
    path = export_torchscript(model, tmp_path / "gstcn.pt")
    loaded = load_torchscript(path)
    assert max_mean_difference(model, loaded) <= MEAN_TOLERANCE


def test_onnx_file_of_a_front_rear_graph_matches_eager_and_the_kernels_refuse_it(tmp_path):
    from gstcn.deploy.fused import supports

    torch.manual_seed(5)
    m = GSTCN(GSTCNConfig(graph="front-rear", observed_input=True)).eval()
    ort = OnnxPredictor(export_onnx(m, tmp_path / "fr.onnx"), threads=1)
    assert max_mean_difference(m, ort, sizes=(1, 37)) <= MEAN_TOLERANCE
    ok, why = supports(m)
    assert not ok and "front-rear" in why


def test_onnx_file_matches_eager_for_any_batch_and_vehicle_count(model, tmp_path):
    path = export_onnx(model, tmp_path / "gstcn.onnx")
    ort = OnnxPredictor(path, threads=1)
    assert max_mean_difference(model, ort, sizes=(1, 5, 37, 120, 240)) <= MEAN_TOLERANCE
    x = example_inputs(20, 3, seed=5)
    x[1][1, 3, :6] = False  # missing history points go through the graph's masks in ONNX too
    with torch.no_grad():
        e = model(*x)
    o = ort(*(t.numpy() for t in x))
    assert torch.allclose(o[..., 2:], e[..., 2:], rtol=1e-4, atol=1e-5)  # sigmas and rho as well
    # one opset per domain (the two traced stages each brought one; quantization tools refuse duplicates)
    import onnx

    domains = [("" if o.domain == "ai.onnx" else o.domain) for o in onnx.load(str(path)).opset_import]
    assert len(domains) == len(set(domains)) and "" in domains


@pytest.mark.parametrize("backend", ["eager-bf16", "onnx-int8", "fused-amx"])
def test_reduced_precision_paths_agree_with_eager_to_their_stated_tolerance(model, backend):
    from gstcn.deploy.export import REDUCED_TOLERANCE, available, optimize

    ok, why = available(backend)
    if not ok:
        pytest.skip(f"{backend}: {why}")
    fast = optimize(model, backend, calibration=[example_inputs(n, 1, seed=n) for n in (5, 30, 120)])
    diff = max_mean_difference(model, fast, sizes=(1, 12, 60, 120))
    assert 0 < diff <= REDUCED_TOLERANCE[backend]  # not the fp32 graph by mistake, and within the tolerance
    hist, hm, vm = example_inputs(30, 2, seed=9)
    with torch.no_grad():
        out = torch.as_tensor(fast(hist, hm, vm))
    assert out.shape == (2, 30, 25, 5) and torch.isfinite(out).all() and (out[..., 2:4] > 0).all()


def test_the_two_stages_compose_to_the_forward_pass(model):
    hist, hm, vm = example_inputs(9, 2, seed=4)
    vm[1, 7:] = False
    with torch.no_grad():
        feats = model.scene_stage(hist, hm, vm)
        tail = model.tail(hist, hm, vm)
        staged = model.vehicle_stage(feats, tail).reshape(2, 9, 25, 5)
        # the per-vehicle stage treats vehicles independently: any slicing of them gives the same rows
        first = model.vehicle_stage(feats[:5], tail[:5])
        assert torch.equal(staged, model(hist, hm, vm))
    assert feats.shape == (18, 25, 32)
    assert torch.allclose(first, staged.reshape(18, 25, 5)[:5], atol=1e-6)


@pytest.mark.parametrize("workers", [2, 3])
def test_onnx_workers_split_the_vehicle_stage_without_changing_outputs(model, tmp_path, workers):
    import onnx

    path = export_onnx(model, tmp_path / "gstcn.onnx")
    assert not model.training  # exporting leaves the model in eval mode (dropout off)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["gstcn.stages"] == "vehicle_features,vehicle_tail->vehicle_params"
    one, many = OnnxPredictor(path, threads=1), OnnxPredictor(path, workers=workers)
    for n, b in ((1, 1), (2, 1), (37, 2), (120, 1)):  # fewer vehicles than workers: no empty slice
        x = example_inputs(n, b, seed=n)
        x[1][0, 0, :4] = False
        a, c = one(*x), many(*x)
        assert c.shape == (b, n, 25, 5)
        assert torch.allclose(a, c, atol=1e-5)
        with torch.no_grad():
            assert float((c[..., :2] - model(*x)[..., :2]).abs().max()) <= MEAN_TOLERANCE
    h, hm, vm = example_inputs(3, 1)
    with pytest.raises(ValueError, match="no vehicles"):
        many(h[:, :0], hm[:, :0], vm[:, :0])


def _fused_or_skip():
    from gstcn.deploy.fused import compiler_available

    ok, why = compiler_available()
    if not ok:
        pytest.skip(f"onnx-fused cannot be built here: {why}")


@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(hidden=20, channels=24, observed_input=True,
                                                            base_velocity="own-or-neighbours")],
                         ids=["default", "padded-gates-recipe-options"])
def test_fused_gru_kernel_equals_the_eager_vehicle_stage(cfg):
    """The C++ per-vehicle stage (deploy/fused.py) gives eager's GRU encoder-decoder and output layer on
    any number of vehicles and threads (fewer vehicles than threads included), all five parameters."""
    _fused_or_skip()
    from gstcn.deploy.fused import FusedVehicleStage

    torch.manual_seed(1)
    m = GSTCN(cfg).eval()
    for p in m.parameters():
        p.data.mul_(1.5)
    for workers in (1, 2, 3):
        fused = FusedVehicleStage(m, workers)
        for n in (1, 2, 37, 120):
            x = example_inputs(n, 1, seed=n)
            x[1][0, 0, :-1] = False
            with torch.no_grad():
                seq, tail = m.scene_stage(*x), m.tail(*x)
                a, c = m.vehicle_stage(seq, tail), fused(seq, tail)
            assert c.shape == a.shape == (n, 25, 5)
            assert torch.allclose(a, c, rtol=1e-4, atol=1e-4), float((a - c).abs().max())


@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(inputs="both", observed_input=True, gcn_layers=2,
                                                            adjacency="distance"),
                                 GSTCNConfig(inputs="position", adjacency="ones"), GSTCNConfig(use_gcn=False),
                                 GSTCNConfig(gcn_layers=2, min_distance=2.5)],
                         ids=["default", "both-observed-2-layers-distance", "position-ones", "no-gcn",
                              "2-layers-min-distance"])
def test_fused_spatial_kernel_equals_the_eager_spatial_stage(cfg):
    """The C++ features + embedding + graph convolution (deploy/fused.py) give eager's spatial_stage on
    padded batches with vehicles missing at some steps, for every input and adjacency option, 1-3 threads."""
    _fused_or_skip()
    from gstcn.deploy.fused import FusedSpatialStage

    torch.manual_seed(2)
    m = GSTCN(cfg).eval()
    for p in m.parameters():
        p.data.mul_(1.5)
    x = example_inputs(37, 2, seed=3)
    x[2][1, 30:] = False
    x[1][0, 4, :5] = False
    x[1][1, 2, :-1] = False
    x[0][0, 7, -1] = x[0][0, 8, -1]  # two vehicles at one point (the minimum distance)
    x[0][1, 30:] = 0.0  # padding as collate_scenes pads: all at the origin
    with torch.no_grad():
        a = m.spatial_stage(*x)
    for workers in (1, 2, 3):
        b = FusedSpatialStage(m, workers)(*x)
        assert b.shape == a.shape == (2, 16, 32, 37)
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-5), float((a - b).abs().max())


@pytest.mark.parametrize("base_velocity", ["own", "own-or-neighbours"])
def test_fused_tail_kernel_equals_the_eager_tail(base_velocity):
    """The C++ means' base (GSTCN.tail): vehicles seen throughout, at the last two points only, at t0 only
    (their neighbours' velocity), padding, and a scene where no vehicle has a velocity."""
    _fused_or_skip()
    from gstcn.deploy.fused import FusedPredictor

    torch.manual_seed(3)
    m = GSTCN(GSTCNConfig(base_velocity=base_velocity, min_distance=1.5)).eval()
    fused = FusedPredictor(m, threads=1)
    x = example_inputs(37, 3, seed=4)
    x[2][1, 30:] = False
    x[1][0, 3, :-2] = False  # 0.2 s velocity
    x[1][0, 5, :-1] = False  # seen at t0 only
    x[1][0, 6, -2] = False  # t0 and 0.4 s before: still the 0.4 s velocity
    x[1][2, :, :-1] = False  # nobody has a velocity: 0
    with torch.no_grad():
        a = m.tail(*x)
    b = fused.tail(*x)
    assert b.shape == a.shape == (3 * 37, 3, 2)
    assert torch.allclose(a, b, rtol=1e-5, atol=1e-4), float((a - b).abs().max())


@pytest.mark.parametrize("winograd", [0, 2, 4], ids=["direct", "winograd-F2", "winograd-F4"])
@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(fut_steps=12, channels=21, tde_layers=3),
                                 GSTCNConfig(hist_steps=6, tde_layers=1)],
                         ids=["default", "12-steps-21-channels-3-layers", "6-history-steps-1-layer"])
def test_fused_tde_kernel_equals_the_eager_temporal_stage(cfg, winograd):
    """The C++ TDE (deploy/fused.py), direct and by Winograd F(2,3) and F(4,3) along the rows, gives eager's
    temporal_stage for vehicle counts that fill the kernel's blocks and leave every remainder (1-3 vectors,
    output channels not a multiple of five), padded batches, scenes split across threads (fewer scenes than
    threads: with 21 feature rows and 1-3 threads a thread's rows are not a multiple of the tile, so its last
    rows take the direct form) and scenes per thread."""
    _fused_or_skip()
    from functools import partial

    from gstcn.deploy.fused import FusedTemporalStage, WinogradTemporalStage

    stage = partial(WinogradTemporalStage, tile=winograd) if winograd else FusedTemporalStage

    torch.manual_seed(4)
    m = GSTCN(cfg).eval()
    for a in m.tde_act:
        a.weight.data.fill_(-0.3)  # a negative slope: the PReLU's both branches matter
    T = cfg.hist_steps
    for n, b in ((1, 1), (17, 3), (40, 2), (64, 1), (120, 1), (130, 4)):
        x = torch.randn(b, T, cfg.channels, n)
        veh_mask = torch.rand(b, n) > 0.2
        x = x * veh_mask.view(b, 1, 1, n)  # spatial_stage keeps padding at zero
        with torch.no_grad():
            a = m.temporal_stage(x, veh_mask)
        for workers in (1, 2, 3):
            c = stage(m, workers)(x, veh_mask)
            assert c.shape == a.shape == (b * n, cfg.fut_steps, cfg.channels)
            assert torch.allclose(a, c, rtol=1e-5, atol=1e-5), (n, b, workers, float((a - c).abs().max()))


def _amx_model_or_skip(cfg, seed):
    """A GSTCN of ``cfg`` (eval mode, weights from ``seed``) for the AMX kernels' tests; skipped with the
    reason where there is no compiler or the CPU / OS gives no AMX."""
    _fused_or_skip()
    from gstcn.deploy.fused import supports_amx

    torch.manual_seed(seed)
    m = GSTCN(cfg).eval()
    ok, why = supports_amx(m)
    if not ok:
        pytest.skip(why)
    return m


@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(fut_steps=12, channels=20, tde_layers=3),
                                 GSTCNConfig(hist_steps=6, tde_layers=1)],
                         ids=["default", "12-steps-20-channels-3-layers", "6-history-steps-1-layer"])
def test_amx_tde_kernel_equals_the_eager_temporal_stage_to_split_bf16(cfg):
    """The TDE on the AMX tile unit (split bf16: hi + lo, three products) gives eager's temporal_stage to
    about 1e-5 of its scale, on the same cases as the fp32 kernel; skipped where the CPU has no AMX."""
    from gstcn.deploy.fused import AmxTemporalStage

    m = _amx_model_or_skip(cfg, seed=4)
    for a in m.tde_act:
        a.weight.data.fill_(-0.3)
    T, worst = cfg.hist_steps, 0.0
    for n, b in ((1, 1), (17, 3), (40, 2), (120, 1), (130, 4)):
        x = torch.randn(b, T, cfg.channels, n)
        veh_mask = torch.rand(b, n) > 0.2
        x = x * veh_mask.view(b, 1, 1, n)
        with torch.no_grad():
            a = m.temporal_stage(x, veh_mask)
        for workers in (1, 2, 3):
            c = AmxTemporalStage(m, workers)(x, veh_mask)
            assert c.shape == a.shape
            err = float((a - c).abs().max())
            assert err <= 2e-5 * max(float(a.abs().max()), 1.0), (n, b, workers, err)  # not plain bf16 (~4e-3)
            worst = max(worst, err)
    assert worst > 0  # the split-bf16 kernel, not an fp32 one by mistake


@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(hidden=20, channels=20, fut_steps=12),
                                 GSTCNConfig(hidden=40, channels=40)],
                         ids=["default", "20-hidden-20-channels-12-steps", "40-hidden-40-channels"])
def test_amx_vehicle_stage_equals_the_eager_vehicle_stage_to_split_bf16(cfg):
    """The GRUs with their products on the AMX tile unit (vehicle_stage_amx) give eager's vehicle_stage to
    split-bf16 precision: vehicle counts below, at and past the kernel's 16- and 32-vehicle groups, inputs
    and hidden units padded to the tiles' 32 (20) and needing two tiles (40), the rows split across
    threads; skipped where the CPU has no AMX."""
    from gstcn.deploy.fused import FusedVehicleStage

    m = _amx_model_or_skip(cfg, seed=5)
    worst = 0.0
    for n in (1, 15, 16, 17, 33, 120):
        seq, tail = torch.randn(n, cfg.fut_steps, cfg.channels), torch.randn(n, 3, 2) * 5
        with torch.no_grad():
            a = m.vehicle_stage(seq, tail)
        for workers in (1, 2, 3):
            c = FusedVehicleStage(m, workers, amx=True)(seq, tail)
            assert c.shape == a.shape == (n, cfg.fut_steps, 5)
            err = float((a - c).abs().max())
            assert err <= 1e-4, (n, workers, err)  # plain bf16 (hi products only): ~5e-3
            worst = max(worst, err)
    assert worst > 0  # the split-bf16 kernel, not the fp32 one by mistake


@pytest.mark.parametrize("backend", ["fused", "fused-winograd", "fused-amx"])
def test_fused_paths_pass_a_nan_on_as_eager_does(model, backend):
    """A NaN position gives NaN outputs where eager's are NaN (the scene's vehicles, through the graph
    convolution) and leaves the other scenes as they were: the kernels' fast exponentials, reciprocals and
    square roots must not turn bad input into plausible numbers."""
    from gstcn.deploy.export import available

    ok, why = available(backend)  # the compiler too
    if not ok:
        pytest.skip(f"{backend}: {why}")
    fast = optimize(model, backend, threads=2)
    h, hm, vm = example_inputs(30, 2, seed=3)
    h[0, 4, 7, 0] = float("nan")
    with torch.no_grad():
        e = model(h, hm, vm)
    got = torch.as_tensor(fast(h, hm, vm))
    assert torch.isnan(e[0]).any(-1).all() and not torch.isnan(e[1]).any()  # eager: every vehicle of scene 0
    assert torch.equal(torch.isnan(got).any(-1), torch.isnan(e).any(-1))
    assert float((got[1, ..., :2] - e[1, ..., :2]).abs().max()) <= 1e-3


@pytest.mark.parametrize("backend", ["onnx-fused", "fused", "fused-winograd"])
def test_fused_paths_match_eager(model, backend):
    _fused_or_skip()
    fused = optimize(model, backend, threads=2)
    for n, b in ((1, 1), (37, 2), (120, 1)):
        x = example_inputs(n, b, seed=n)
        with torch.no_grad():
            e = model(*x)
        got = fused(*x)
        assert got.shape == (b, n, 25, 5)
        assert float((got[..., :2] - e[..., :2]).abs().max()) <= MEAN_TOLERANCE
        assert torch.allclose(got[..., 2:], e[..., 2:], rtol=1e-4, atol=1e-5)  # sigmas and rho
    with pytest.raises(ValueError, match="no GRU"):
        optimize(GSTCN(GSTCNConfig(use_gru=False)).eval(), backend)
    if backend != "onnx-fused":
        with pytest.raises(ValueError, match="no TDE"):
            optimize(GSTCN(GSTCNConfig(use_tde=False)).eval(), backend)
        h, hm, vm = example_inputs(5, 1, seed=2)
        with pytest.raises(ValueError, match="15 history points, the model takes 16"):
            fused(h[:, :, 1:], hm[:, :, 1:], vm)


def test_fused_stage_times_are_taken_inside_the_pass(model):
    """The fused path's per-stage split (gstcn bench infer) reads clock stamps at its barriers: two positive
    times whose sum is about one pass, and the pass's predictions are unchanged by the stamping."""
    _fused_or_skip()
    fused = optimize(model, "fused", threads=2)
    x = example_inputs(60, 1, seed=6)
    scene, vehicle = fused.stage_times(*x)
    assert scene > 0 and vehicle > 0 and scene + vehicle < 1000
    with torch.no_grad():
        assert float((fused(*x)[..., :2] - model(*x)[..., :2]).abs().max()) <= MEAN_TOLERANCE


def test_fused_path_reuses_its_buffers_safely(model):
    """The fused path keeps its work buffers between calls of one shape: calls of other shapes in between,
    and calls from two threads at once (one of them then allocates its own), give eager's predictions."""
    _fused_or_skip()
    import threading

    fused = optimize(model, "fused", threads=2)
    scenes = [example_inputs(n, b, seed=n) for n, b in ((37, 1), (120, 1), (37, 2), (37, 1))]
    with torch.no_grad():
        want = [model(*x)[..., :2] for x in scenes]
    for x, w in zip(scenes * 2, want * 2):
        assert float((fused(*x)[..., :2] - w).abs().max()) <= MEAN_TOLERANCE
    worst = []

    def hammer(x, w):
        for _ in range(20):
            worst.append(float((fused(*x)[..., :2] - w).abs().max()))

    threads = [threading.Thread(target=hammer, args=(scenes[k], want[k])) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(worst) == 40 and max(worst) <= MEAN_TOLERANCE


@pytest.mark.parametrize("fail_part", [0, 1])
def test_fused_path_raises_a_failing_threads_error_instead_of_hanging(model, fail_part):
    """The kernels' threads meet at spinning barriers: when one fails (the caller's part 0 or a worker's),
    the others must stop at their next barrier and the call raise that part's own error (not hang, not
    'another thread failed'); the predictor works afterwards."""
    _fused_or_skip()
    import threading

    fused = optimize(model, "fused", threads=2)
    x = example_inputs(37, 1, seed=5)
    errors = []
    call = threading.Thread(target=lambda: errors.append(pytest.raises(
        RuntimeError, fused._kernels_only, *x, fail_part=fail_part)), daemon=True)
    call.start()
    call.join(timeout=60)
    assert not call.is_alive(), "the fused call hung after a thread failed"
    assert errors and f"part {fail_part} failed on purpose" in str(errors[0].value)
    with torch.no_grad():
        assert float((fused(*x)[..., :2] - model(*x)[..., :2]).abs().max()) <= MEAN_TOLERANCE


def test_onnx_workers_need_a_staged_file(tmp_path):
    from gstcn.models.registry import build_model

    vlstm = build_model("vlstm").eval()
    path = export_onnx(vlstm, tmp_path / "vlstm.onnx")  # a baseline: one traced graph, no stages
    assert max_mean_difference(vlstm, OnnxPredictor(path), sizes=(3, 20)) <= MEAN_TOLERANCE
    with pytest.raises(ValueError, match="not a staged GSTCN export"):
        OnnxPredictor(path, workers=2)
    with pytest.raises(ValueError, match="workers must be at least 1"):
        OnnxPredictor(path, workers=0)


def test_torch_compile_matches_eager(model):
    comp = optimize(model, "compile")
    assert max_mean_difference(model, comp, sizes=(7,), batch=1) <= MEAN_TOLERANCE


# ---------------------------------------------------------------- online predictor

def _scene_data():
    df = synthetic_tracks(n_lanes=3, per_lane=4, seconds=12, gap=22.0, speed=20.0)
    # give vehicles different speeds and a little weave, so the graph and the history matter
    rng = np.random.default_rng(0)
    for vid in df["vehicle_id"].unique():
        sel = df["vehicle_id"] == vid
        f = df.loc[sel, "frame"].to_numpy()
        df.loc[sel, "lon"] += rng.uniform(-3, 3) * f * 0.1
        df.loc[sel, "lat"] += 0.3 * np.sin(f * 0.1 * rng.uniform(0.2, 1.0))
    late = df["vehicle_id"] == 6  # enters 1.2 s into the first history window
    df = df[~(late & (df["frame"] < 12))]
    return build_scenes(Tracks(df.reset_index(drop=True), {}, source="test"), SceneConfig())


def _feed_scene(pred, ds, scene, hz=5, with_lanes=True):
    """Replay the members of one scene through the online predictor up to its t0 (with their lanes, or
    without any)."""
    g = ds.gather([scene])
    tr = g["track"][0]
    vids = ds.trk_vid[tr]
    t0 = int(ds.sc_t0[scene])
    rows = ds.trk_off[tr] + (t0 - ds.trk_start[tr]) // ds.config.step
    lanes = ds.lane[rows]
    out = None
    for k in range(ds.config.hist_steps):
        ok = g["hist_mask"][0, :, k]
        out = pred.update(k * 0.2, vids[ok], g["hist"][0, ok, k], lanes=lanes[ok] if with_lanes else None,
                          ego=vids[g["centre"][0]])
    return out, vids


def test_online_predictor_gives_the_batch_path_predictions(model):
    ds = _scene_data()
    # a scene whose history has the late vehicle entering
    scene = next(s for s in range(len(ds)) if not ds.gather([s])["hist_mask"].all())
    out, vids = _feed_scene(OnlinePredictor(model), ds, scene)
    b = collate_scenes(ds, [scene])
    with torch.no_grad():
        p = model(*b.inputs)[0].double().numpy()
    assert list(out.ids) == list(vids)  # same canonical order
    origin = b.origin[0].numpy()
    assert np.abs(out.mean - (p[..., :2] + origin)).max() < 1e-4
    assert np.allclose(out.cov[..., 0, 0], p[..., 2] ** 2, rtol=1e-5)
    assert (out.observed == b.hist_mask[0].numpy()).all()
    assert out.latency_ms > 0 and out.model_ms > 0


@pytest.mark.parametrize("backend", ["onnx-parallel", "onnx-fused", "fused", "onnx"])
def test_online_scene_mode_on_a_deployed_path_gives_the_eager_predictions(model, backend):
    """A deployed path cut into its stages (onnx-parallel) puts each scene's centre alone through its
    per-vehicle stage, as eager does; the others (onnx: one session; fused, onnx-fused: where that was no
    faster) run their whole pass. Either way each vehicle gets eager's scene-mode prediction."""
    from gstcn.deploy.export import available
    from gstcn.deploy.online import _staged

    ok, why = available(backend)
    if not ok:
        pytest.skip(f"{backend}: {why}")
    fast = optimize(model, backend, threads=2)
    assert _staged(fast) == (backend == "onnx-parallel")
    df = weaving_tracks(seconds=12, n_lanes=4, per_lane=6)
    preds = {"eager": OnlinePredictor(model), backend: OnlinePredictor(fast)}
    for f in 2 * np.arange(16):
        g = df[df["frame"] == f]
        outs = {k: p.update(f * 0.1, g["vehicle_id"].to_numpy(), g[["lon", "lat"]].to_numpy(),
                            lanes=g["lane"].to_numpy()) for k, p in preds.items()}
    assert list(outs["eager"].ids) == list(outs[backend].ids) and len(outs["eager"].ids) == 24
    assert np.abs(outs["eager"].mean - outs[backend].mean).max() < MEAN_TOLERANCE
    assert np.allclose(outs["eager"].cov, outs[backend].cov, rtol=1e-3, atol=1e-5)


def test_online_predictor_predicts_each_vehicle_as_the_centre_of_its_own_scene(model):
    """A frame of a road longer than a scene (4 lanes, vehicles over 150 m): every vehicle is predicted as
    ``gstcn prepare`` made it a scene's centre (members within +-100 m and one lane each side), which is
    what the model was trained and evaluated on: each centre of the batch path's scenes at that moment gets
    the batch path's prediction. The whole frame as one graph (``neighbourhood="frame"``) does not."""
    df = weaving_tracks(seconds=12, n_lanes=4, per_lane=6)
    tracks = Tracks(df, {}, source="test")
    ds = build_scenes(tracks, SceneConfig())
    t0 = int(np.bincount(ds.sc_t0).argmax())  # the moment with the most scenes
    scenes = np.flatnonzero(ds.sc_t0 == t0)
    assert len(scenes) == 24 and (ds.sc_n[scenes] < 24).all()  # every vehicle a centre, none sees all
    frames = t0 - 2 * np.arange(ds.config.hist_steps)[::-1]
    online = {mode: OnlinePredictor(model, neighbourhood=mode) for mode in ("scene", "frame")}
    for f in frames:
        g = df[df["frame"] == f]
        outs = {mode: pred.update(f * 0.1, g["vehicle_id"].to_numpy(), g[["lon", "lat"]].to_numpy(),
                                  lanes=g["lane"].to_numpy()) for mode, pred in online.items()}
    b = collate_scenes(ds, scenes)
    with torch.no_grad():
        p = model(*b.inputs).double().numpy()
    gap = {"scene": 0.0, "frame": 0.0}
    for k, s in enumerate(scenes):
        c = int(b.centre[k])
        vid = ds.trk_vid[ds.members[ds.sc_off[s] + c]]
        batch_mean = p[k, c, :, :2] + b.origin[k].numpy()
        for mode, out in outs.items():
            gap[mode] = max(gap[mode], float(np.abs(out.by_id(vid)[0] - batch_mean).max()))
    assert gap["scene"] < 1e-4
    assert gap["frame"] > 1e-2
    with pytest.raises(ConfigError, match="neighbourhood"):
        OnlinePredictor(model, neighbourhood="graph")
    # a model of data prepared with other neighbourhoods (--adjacent-lanes 0: own lane only) carries them in
    # its spec, and the online predictor cuts its scenes so
    from gstcn.models.registry import build_model

    own_lane = build_scenes(tracks, SceneConfig(adjacent_lanes=0))
    assert own_lane.spec.adjacent_lanes == 0
    narrow = build_model("gstcn", spec=own_lane.spec).eval()
    narrow.load_state_dict(model.state_dict())
    pred = OnlinePredictor(narrow)
    for f in frames:
        g = df[df["frame"] == f]
        out = pred.update(f * 0.1, g["vehicle_id"].to_numpy(), g[["lon", "lat"]].to_numpy(), lanes=g["lane"].to_numpy())
    scenes = np.flatnonzero(own_lane.sc_t0 == t0)
    b = collate_scenes(own_lane, scenes)
    with torch.no_grad():
        p = narrow(*b.inputs).double().numpy()
    for k, s in enumerate(scenes):
        c = int(b.centre[k])
        vid = own_lane.trk_vid[own_lane.members[own_lane.sc_off[s] + c]]
        assert np.abs(out.by_id(vid)[0] - (p[k, c, :, :2] + b.origin[k].numpy())).max() < 1e-4


def test_online_predictor_orders_vehicles_as_the_model_was_trained_without_lanes_too(model):
    """A model trained in the lane order (every model prepared by default; its spec says so) gets a frame
    without lanes in the lane order too, each vehicle's lane from its lateral position as data preparation
    takes it: the batch path's order and predictions. (Until 2026-12-24 such a frame went front to rear
    across lanes, which the recipe's model reads 13% worse on the US-101 test split.) An explicit ``order``
    still overrides, and a model trained front to rear is fed front to rear."""
    from gstcn.models.registry import build_model

    assert spec_of(model).order == "lane"
    ds = _scene_data()
    scene = next(s for s in range(len(ds)) if not ds.gather([s])["hist_mask"].all())
    with_lanes, vids = _feed_scene(OnlinePredictor(model), ds, scene)
    without, _ = _feed_scene(OnlinePredictor(model), ds, scene, with_lanes=False)
    assert list(without.ids) == list(with_lanes.ids) == list(vids)
    np.testing.assert_array_equal(without.mean, with_lanes.mean)
    across, _ = _feed_scene(OnlinePredictor(model, order="longitudinal"), ds, scene)
    assert sorted(across.ids) == sorted(vids) and list(across.ids) != list(vids)
    lon = dict(zip(vids, ds.gather([scene])["hist"][0, :, -1, 0]))  # at t0
    assert all(lon[a] >= lon[b] for a, b in zip(across.ids[:-1], across.ids[1:]))  # front to rear
    front_to_rear = build_model("gstcn", spec=replace(spec_of(model), order="longitudinal")).eval()
    own, _ = _feed_scene(OnlinePredictor(front_to_rear), ds, scene, with_lanes=False)
    assert list(own.ids) == list(across.ids)


@pytest.mark.parametrize("backend", ["onnx-fused", "fused"])
def test_online_predictor_runs_on_the_fused_paths(model, backend):
    """An engineer's stack: the online predictor around ``optimize(model, 'fused')`` (or 'onnx-fused')
    gives the eager model's online predictions."""
    _fused_or_skip()
    ds = _scene_data()
    scene = next(s for s in range(len(ds)) if not ds.gather([s])["hist_mask"].all())
    eager, _ = _feed_scene(OnlinePredictor(model), ds, scene)
    fused, _ = _feed_scene(OnlinePredictor(optimize(model, backend, threads=2)), ds, scene)
    assert list(fused.ids) == list(eager.ids)
    assert np.abs(fused.mean - eager.mean).max() < 1e-4
    assert np.allclose(fused.cov, eager.cov, rtol=1e-4, atol=1e-6)


def test_online_vehicles_entering_leaving_and_skipping_frames(model):
    pred = OnlinePredictor(model, max_gap=1.0)
    x = {1: 0.0, 2: 30.0, 3: -30.0, 4: 60.0}
    v = {1: 20.0, 2: 25.0, 3: 15.0, 4: 22.0}
    out = None
    for k in range(40):  # 10 Hz for 4 s
        t = k * 0.1
        ids = [1, 3]
        if k < 5:
            ids.append(2)  # leaves after 0.4 s
        if k >= 25:
            ids.append(4)  # enters at 2.5 s
        if k not in (33, 34):
            ids.append(5)  # skips two frames
        ids = sorted(ids)
        xy = [(x.get(i, 90.0) + v.get(i, 18.0) * t, 3.66 * (i % 3)) for i in ids]
        out = pred.update(t, ids, xy)
    assert sorted(out.ids.tolist()) == [1, 3, 4, 5]
    assert 2 not in pred.tracks  # absent for more than max_gap: forgotten
    m4 = out.observed[out.ids.tolist().index(4)]
    assert m4.sum() == 8 and m4[-8:].all()  # entered at 2.5 s: grid points 2.5, 2.7, ..., 3.9 s
    k5 = out.ids.tolist().index(5)
    assert out.observed[k5].all()  # the skipped frames are bridged
    mean5, _ = out.by_id(5)
    assert mean5.shape == (25, 2)
    # coming back after a longer absence starts a new history
    out = pred.update(5.5, [1, 2], [(110.0, 0.0), (30 + 25 * 5.5, 3.66)])
    assert out.observed[out.ids.tolist().index(2)].sum() == 1


def test_online_10hz_input_equals_5hz_input(model):
    def run(step):
        pred = OnlinePredictor(model)
        out = None
        for k in range(0, 31, step):
            t = round(k * 0.1, 10)
            out = pred.update(t, [7, 8, 9], [(20 * t, 0.0), (30 + 24 * t, 3.7), (-25 + 21 * t + 0.1 * t * t, 3.5)])
        return out
    a, b = run(1), run(2)
    assert np.abs(a.mean - b.mean).max() < 1e-4


@pytest.mark.parametrize("t0", [1.7e9, 5e10])
def test_online_predictions_do_not_depend_on_the_clocks_origin(model, t0):
    """Epoch seconds, and a clock that adds its frame period up (t += 0.1), give the predictions of a clock
    from 0: the frame times drift from the 0.2 s grid by a few float64 spacings, which must not make a vehicle
    first seen at the oldest grid point unobserved there (it did with a fixed 1e-6 s tolerance: 3 of 48
    points lost, the means 0.14 m off at 1.7e9 s)."""
    def run(start, accumulate):
        pred, t, out = OnlinePredictor(model), start, None
        for k in range(31):
            dt = k * 0.1
            t = t if accumulate else start + dt
            out = pred.update(t, [7, 8, 9], [(20 * dt, 0.0), (30 + 24 * dt, 3.7), (-25 + 21 * dt, 3.5)])
            t += 0.1
        return out
    ref = run(0.0, False)
    for accumulate in (False, True):
        out = run(t0, accumulate)
        assert (out.observed == ref.observed).all() and out.observed.sum() == 3 * 16
        assert np.abs(out.mean - ref.mean).max() < 1e-4


def test_online_forgetting_does_not_depend_on_the_clocks_origin(model):
    """A vehicle absent for exactly max_gap is kept, so when it is back its earlier observations still fill
    its history, also where epoch nanoseconds in seconds stretch that absence by a float64 spacing (0.3 s read
    as 0.3 + 1.9e-7 s here): the forgetting uses the history's time tolerance, not a fixed 1e-9 s."""
    def run(clock):
        pred = OnlinePredictor(model, max_gap=0.3)
        kept, observed = [], None
        for k in range(9):
            ids = [7, 8] if k not in (4, 5, 6) else [7]  # vehicle 8 seen at k = 3, absent 0.3 s at k = 6
            out = pred.update(clock(k), ids, [(20 * k * 0.1, 0.0), (30 + 24 * k * 0.1, 3.7)][:len(ids)])
            kept.append(8 in pred.tracks)
            if k == 7:  # back: its history holds the points up to k = 3 (a new track would hold one point)
                observed = out.observed[out.ids.tolist().index(8)]
        return kept, observed
    epoch_ns = 1_700_000_000_123_456_789
    assert (epoch_ns + 600_000_000) / 1e9 - (epoch_ns + 300_000_000) / 1e9 > 0.3 + 1e-9  # the stretched absence
    kept, observed = run(lambda k: k * 0.1)
    assert kept == [True] * 9 and observed.sum() == 3  # grid points 0.1, 0.3 and 0.7 s
    kept_epoch, observed_epoch = run(lambda k: (epoch_ns + k * 100_000_000) / 1e9)
    assert kept_epoch == kept and (observed_epoch == observed).all()


def test_online_caller_coordinates_round_trip(model):
    tf = SourceTransform(matrix=np.array([[0.0, 1.0], [-1.0, 0.0]]), offset=np.array([5.0, -2.0]))
    road = [[(20 * t, 0.0), (30 + 24 * t, 3.7)] for t in np.arange(16) * 0.2]
    plain, moved = OnlinePredictor(model), OnlinePredictor(model, transform=tf)
    for k, r in enumerate(road):
        r = np.asarray(r)
        a = plain.update(k * 0.2, [1, 2], r)
        b = moved.update(k * 0.2, [1, 2], tf.road_to_source(r))
    assert np.abs(tf.source_to_road(b.mean.reshape(-1, 2)).reshape(b.mean.shape) - a.mean).max() < 1e-6


def test_online_rejects_bad_frames(model):
    pred = OnlinePredictor(model)
    pred.update(0.0, [1], [(0.0, 0.0)])
    with pytest.raises(ValueError, match="increasing time"):
        pred.update(0.0, [1], [(0.0, 0.0)])
    # within the frame times' tolerance of the last: the same moment, whose positions would never be read
    with pytest.raises(ValueError, match=r"increasing time.*the same moment"):
        pred.update(5e-7, [1], [(10.0, 0.0)])
    with pytest.raises(ValueError, match="duplicate"):
        pred.update(0.2, [1, 1], [(0.0, 0.0), (1.0, 0.0)])
    with pytest.raises(ValueError, match=r"\[n, 2\]"):
        pred.update(0.4, [1, 2], [(0.0, 0.0)])
    with pytest.raises(ValueError, match="non-finite"):
        pred.update(0.6, [1], [(np.nan, 0.0)])


@pytest.mark.parametrize("frame, error, match", [
    (dict(t=float("inf")), ValueError, "finite"),
    (dict(t=float("nan")), ValueError, "finite"),
    (dict(t="0.4"), TypeError, "number of seconds"),
    (dict(ego=99), ValueError, "ego vehicle 99"),
    (dict(lanes=[1]), ValueError, "lanes must be one value per vehicle"),
    (dict(lanes=[1, -2]), ValueError, "whole numbers from 0"),
    (dict(lanes=[1, 1e30]), ValueError, "whole numbers from 0 .* to 100"),
    (dict(ids=[1, None]), ValueError, r"all integers or all strings, got \['NoneType', 'int'\]"),
    (dict(lengths=[4.5, np.nan]), ValueError, "lengths must be finite"),
    (dict(ids=[1.0, np.nan]), ValueError, "NaN"),
    (dict(positions=[(0.0, "a"), (1.0, 0.0)]), ValueError, "not numbers"),
])
def test_online_predictor_validates_a_frame_before_changing_state(model, frame, error, match):
    """Every bad input is refused with a message, and the predictor is as it was: a corrected frame at the
    same time is then accepted."""
    pred = OnlinePredictor(model)
    pred.update(0.0, [1, 2], [(0.0, 0.0), (20.0, 3.6)])
    before = {v: list(tr.times) for v, tr in pred.tracks.items()}
    args = dict(t=0.2, ids=[1, 2], positions=[(4.0, 0.0), (24.0, 3.6)]) | frame
    with pytest.raises(error, match=match):
        pred.update(args.pop("t"), args.pop("ids"), args.pop("positions"), **args)
    assert {v: list(tr.times) for v, tr in pred.tracks.items()} == before and pred._last_t == 0.0
    out = pred.update(0.2, [1, 2], [(4.0, 0.0), (24.0, 3.6)], ego=2)
    assert np.isfinite(out.mean).all()


def test_online_an_empty_frame_as_lists_and_a_reused_id_starts_a_new_track(model):
    """An empty frame may come as plain lists; an id that jumps farther than a vehicle can drive (prepare's
    --max-speed, 50 m/s) since its last observation is another vehicle: its history starts anew instead of
    becoming motion (330 m in 0.6 s read as 16 observed points of a fast car)."""
    pred = OnlinePredictor(model)
    assert len(pred.update(-0.2, [], []).ids) == 0
    for k in range(16):
        out = pred.update(0.2 * k, [5, 6], [(20.0 * 0.2 * k, 0.0), (30 + 20.0 * 0.2 * k, 3.6)])
    assert out.observed.all()
    out = pred.update(3.6, [5, 6], [(400.0, 0.0), (30 + 20.0 * 3.6, 3.6)])
    seen = dict(zip(out.ids.tolist(), out.observed))
    assert seen[5].sum() == 1 and seen[5][-1] and seen[6].all()
    # mixed integer types from a Python list are integers
    ids = np.array([5, np.int64(6)], dtype=object)
    assert sorted(pred.update(3.8, ids, [(404.0, 0.0), (106.0, 3.6)]).ids) == [5, 6]
    big = [2 ** 64 + 1, 2 ** 64 + 2]  # beyond int64: taken as they are
    assert sorted(pred.update(4.0, big, [(408.0, 0.0), (110.0, 3.6)]).ids) == big


def test_online_latency_log_is_bounded(model):
    from gstcn.deploy import online

    pred = OnlinePredictor(model)
    for k in range(30):
        pred.update(0.2 * k, [1], [(4.0 * k, 0.0)])
    assert len(pred.latencies) == 30 and pred.latencies.maxlen == online.LATENCY_WINDOW


def test_predict_arrays_refuses_infinite_points_no_vehicles_and_bad_centres(model):
    from gstcn.predict import predict_arrays

    h = np.cumsum(np.ones((3, 16, 2)), axis=1)
    h[1, 4, 0] = np.inf
    with pytest.raises(ValueError, match="vehicle 1 at point 4 is infinite"):
        predict_arrays(model, h)
    with pytest.raises(ValueError, match="no vehicle"):
        predict_arrays(model, np.zeros((0, 16, 2)))
    h[1, 4, 0] = np.nan  # missing: fine
    with pytest.raises(ValueError, match="centre must be a vehicle index"):
        predict_arrays(model, h, centre=3)
    mu, cov = predict_arrays(model, h, centre=2)
    assert np.isfinite(mu).all() and np.isfinite(cov).all()
    # lengths (front-bumper sources): one per vehicle or one for all, finite and >= 0 (a NaN one was taken,
    # its vehicle's history became 0 while its mask stayed on, and the other vehicles' predictions moved)
    for bad, match in (([4.5, np.nan, 4.5], "vehicle 1's is nan"), ([4.5, 4.5, -1.0], "vehicle 2's is -1"),
                       ([4.5] * 6, r"one number per vehicle \(3\)")):
        with pytest.raises(ValueError, match=match):
            predict_arrays(model, h, centre=2, lengths=bad)
    np.testing.assert_array_equal(predict_arrays(model, h, centre=2, lengths=4.5)[0],
                                  predict_arrays(model, h, centre=2, lengths=[4.5] * 3)[0])
