"""GSTCN with maneuver classes (``--maneuvers``, GSTCN-M): CS-LSTM-M's six lateral x longitudinal classes
on GSTCN's encoder, the decoder conditioned on them."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gstcn.data.batching import collate_scenes
from gstcn.deploy.export import example_inputs
from gstcn.models.baselines import maneuver_labels
from gstcn.models.common import has_maneuvers
from gstcn.models.gstcn import GSTCN, GSTCNConfig
from gstcn.models.registry import build_model


@pytest.fixture(scope="module")
def gstcn_m():
    torch.manual_seed(0)
    m = GSTCN(GSTCNConfig(use_maneuvers=True, distribution="student-t")).eval()
    for p in m.parameters():  # larger weights than at init, so that the modes differ
        p.data.mul_(1.5)
    return m


def test_forward_is_the_most_probable_of_the_six_modes(gstcn_m):
    hist, hm, vm = example_inputs(11, 3, seed=1)
    vm[2, 7:] = False
    with torch.no_grad():
        params, probs = gstcn_m.forward_modes(hist, hm, vm)
        out = gstcn_m(hist, hm, vm)
    assert params.shape == (6, 3, 11, 25, 5) and probs.shape == (6, 3, 11)
    assert torch.allclose(probs.sum(0), torch.ones(3, 11), atol=1e-6)
    # mode order: lateral class i, longitudinal j at 2 i + j, as CS-LSTM-M's forward_modes
    top = probs.argmax(0)
    picked = params.gather(0, top[None, :, :, None, None].expand(1, *params.shape[1:]))[0]
    assert torch.allclose(out, picked, atol=1e-6)
    assert (params[0] - params[2]).abs().max() > 1e-3  # the classes do change the trajectory
    assert has_maneuvers(gstcn_m) and not has_maneuvers(GSTCN())


@pytest.mark.parametrize("arch", ["gstcn-m", "cslstm-m"])
def test_loss_is_the_nll_under_the_true_maneuvers_plus_their_cross_entropy(arch, gstcn_m, tiny_data):
    """... the cross-entropy over the vehicles with a future point only: one without any has no true
    maneuver, and its placeholder label (keep, normal) must not be taught."""
    from gstcn.gaussian import dof_of, masked_nll

    torch.manual_seed(0)
    model = gstcn_m
    if arch == "cslstm-m":
        model = build_model("cslstm-m").eval()
        for p in model.parameters():  # as gstcn_m: larger weights, so that the vehicles' class odds differ
            p.data.mul_(2.0)
    _, _, ds = tiny_data
    b = collate_scenes(ds, ds.indices("train")[:2])  # few vehicles: one more in the mean shows
    hist, hm, vm = b.inputs
    i, j = map(int, torch.nonzero(vm & b.fut_mask.any(-1))[-1])
    b.fut_mask[i, j] = False  # a vehicle that leaves sensor range right after t0
    lat, lon = maneuver_labels(hist, b.fut, b.fut_mask, 0.8, hm)
    with torch.no_grad():
        loss = model.training_loss(b)
        params, probs = model.forward_modes(hist, hm, vm)
    true = params.gather(0, (2 * lat + lon)[None, :, :, None, None].expand(1, *params.shape[1:]))[0]
    nll = masked_nll(true, b.fut, b.fut_mask, dof_of(model))
    p_lat = probs.reshape(3, 2, *probs.shape[1:]).sum(1)  # [3, B, N]
    p_lon = probs.reshape(3, 2, *probs.shape[1:]).sum(0)
    ce = -(p_lat.gather(0, lat[None]).log() + p_lon.gather(0, lon[None]).log())[0]
    has_future = vm & b.fut_mask.any(-1)
    assert not has_future[i, j] and vm[i, j]
    assert abs(float(loss - (nll + ce[has_future].mean()))) < 1e-5 * float(loss)
    assert abs(float(loss - (nll + ce[vm].mean()))) > 1e-4 * float(loss)


def test_trains_resumes_and_is_scored_as_a_mixture_from_the_command_line(tiny_data, tmp_path):
    from gstcn.cli import main
    from gstcn.models.checkpoint import load_model

    _, npz, _ = tiny_data
    run = tmp_path / "run"
    assert main(["train", "--data", str(npz), "--run", str(run), "--epochs", "1", "--patience", "0",
                 "--batch-size", "16", "--maneuvers"]) == 0
    assert main(["train", "--data", str(npz), "--run", str(run), "--epochs", "2", "--resume"]) == 0
    m = load_model(run / "checkpoints" / "last.ckpt")
    assert isinstance(m, GSTCN) and m.cfg.use_maneuvers
    out = tmp_path / "eval"
    assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.ckpt"), "--data", str(npz),
                 "--samples", "2", "--no-cv", "--out", str(out)]) == 0
    import json

    rep = json.loads(out.with_suffix(".json").read_text())
    assert set(rep["results"]) == {"GSTCN", "GSTCN (mixture)"}
    assert rep["results"]["GSTCN (mixture)"]["mean"]["modes"] == 6


def test_validation_nll_is_that_of_the_predicted_mixture(tiny_data, tmp_path):
    """A model with maneuvers is selected on what it predicts: val_nll is its mixture's NLL (as `gstcn
    evaluate` scores it), not its training loss, which decodes under the maneuvers read from the future."""
    import csv
    import json

    from gstcn.cli import main

    _, npz, _ = tiny_data
    run = tmp_path / "run"
    # one validation batch, so that the epoch's val_nll is the mean over all the split's points
    assert main(["train", "--data", str(npz), "--run", str(run), "--epochs", "1", "--patience", "0",
                 "--batch-size", "4096", "--maneuvers", "--distribution", "student-t"]) == 0
    rows = [r for r in csv.DictReader(open(run / "logs" / "version_0" / "metrics.csv")) if r.get("val_nll")]
    out = tmp_path / "eval"
    assert main(["evaluate", "--checkpoint", str(run / "checkpoints" / "last.ckpt"), "--data", str(npz),
                 "--split", "val", "--samples", "0", "--no-cv", "--out", str(out)]) == 0
    res = json.loads(out.with_suffix(".json").read_text())["results"]
    assert float(rows[-1]["val_nll"]) == pytest.approx(res["GSTCN (mixture)"]["mean"]["nll"], rel=1e-4)
    assert res["GSTCN (mixture)"]["mean"]["nll"] != pytest.approx(res["GSTCN"]["mean"]["nll"], rel=1e-3)
    # and its validation RMSE is that of the most probable maneuver, taken from the same six decoded modes
    assert float(rows[-1]["val_rmse_avg"]) == pytest.approx(res["GSTCN"]["mean"]["rmse_avg"], rel=1e-5)


def test_what_does_not_take_maneuvers_says_so():
    from gstcn.deploy.fused import supports
    from gstcn.models.reference import reference_forward

    m = GSTCN(GSTCNConfig(use_maneuvers=True)).eval()
    ok, why = supports(m)
    assert not ok and "maneuver" in why
    with pytest.raises(ValueError, match="maneuver"):
        reference_forward(m, *example_inputs(4, 1))
    with pytest.raises(ValueError, match="--no-gru"):
        GSTCN(GSTCNConfig(use_maneuvers=True, use_gru=False))
    with pytest.raises(ValueError, match="eager-bf16"):
        from gstcn.deploy.export import _optimized

        _optimized(m, "eager-bf16", None, 1, None)
    with pytest.raises(ValueError, match="onnx-int8"):
        _optimized(m, "onnx-int8", None, 1, None)
    assert build_model("gstcn", {"use_maneuvers": True}).cfg.use_maneuvers


def test_onnx_file_of_a_model_with_maneuvers_matches_eager(gstcn_m, tmp_path):
    pytest.importorskip("onnxruntime")
    from gstcn.deploy.export import OnnxPredictor, export_onnx

    ort = OnnxPredictor(export_onnx(gstcn_m, tmp_path / "m.onnx"), threads=1)
    for n, b in ((1, 1), (23, 2)):
        x = example_inputs(n, b, seed=n)
        with torch.no_grad():
            assert np.abs(ort(*(t.numpy() for t in x)) - gstcn_m(*x).numpy()).max() <= 1e-4
