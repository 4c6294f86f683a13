"""`gstcn bench infer/train`, `gstcn export`, `gstcn replay` end to end on tiny synthetic data."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gstcn.cli import main


def test_bench_infer_reports_every_path_and_ratios(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "infer", "--vehicles", "4", "12", "--batch", "1", "2", "--repeats", "2", "--warmup", "1",
                 "--backends", "reference", "eager", "torchscript", "onnx", "--baselines", "vlstm", "cslstm",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| GSTCN onnx | 12 | 1 |" in text
    assert "target:" not in text  # the targets are stated for 120 vehicles only, not measured here
    res = json.loads(out.read_text())
    rows = res["rows"]
    paths = {r["path"] for r in rows}
    assert {"GSTCN reference (loops)", "GSTCN eager", "GSTCN torchscript", "GSTCN onnx", "V-LSTM eager",
            "CS-LSTM eager", "CS-LSTM per target (as published)"} <= paths
    for r in rows:
        assert r["median_ms"] > 0 and r["p25_ms"] <= r["median_ms"] <= r["p75_ms"]
        assert r["ms_per_vehicle"] == pytest.approx(r["median_ms"] / (r["batch"] * r["vehicles"]))
        assert "speedup_vs_reference" in r  # the reference ran for every vehicle count
    assert not any(r["kind"] in ("reference", "cslstm-per-target") and r["batch"] > 1 for r in rows)
    assert res["machine"]["threads"] >= 1


def test_bench_train_compares_models_with_the_loader(tiny_data, capsys):
    _, npz, _ = tiny_data
    assert main(["bench", "train", "--models", "gstcn", "vlstm", "--steps", "1", "--batch", "4", "--data",
                 str(npz)]) == 0
    text = capsys.readouterr().out
    assert "| GSTCN | 4 x 15 |" in text and "data loader on" in text


def test_export_command_checks_the_file_against_eager(tiny_checkpoint, tmp_path, capsys):
    from gstcn.deploy.export import OnnxPredictor, load_torchscript

    assert main(["export", "--checkpoint", str(tiny_checkpoint), "--format", "onnx", "--out",
                 str(tmp_path / "m.onnx")]) == 0
    assert "within the 0.0001 m tolerance" in capsys.readouterr().out
    assert main(["export", "--checkpoint", str(tiny_checkpoint), "--format", "torchscript", "--out",
                 str(tmp_path / "m.pt")]) == 0
    OnnxPredictor(tmp_path / "m.onnx")
    load_torchscript(tmp_path / "m.pt")


def test_replay_feeds_a_file_through_the_online_predictor(tiny_data, tiny_checkpoint, tmp_path, capsys):
    raw, _, _ = tiny_data
    assert main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--seconds", "6"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 60 and res["vehicles_per_frame"] == 15
    assert res["latency_ms"]["median"] > 0 and res["error_points"] > 0
    assert np.isfinite(res["rmse_m"]["1s"]) and res["rmse_m"]["1s"] < res["rmse_m"]["3s"]
    # the same with the exported ONNX model
    main(["export", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "m.onnx")])
    capsys.readouterr()
    assert main(["replay", str(raw), "--onnx", str(tmp_path / "m.onnx"), "--seconds", "2", "--hz", "5"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 10


def test_targets_are_judged_on_the_120_vehicle_batch_1_rows():
    from gstcn.bench.infer import check_targets

    def row(path, kind, ms):
        return {"path": path, "kind": kind, "vehicles": 120, "batch": 1, "median_ms": ms, "ms_per_vehicle": ms / 120}
    rows = [row("GSTCN eager", "eager", 9.0), row("GSTCN onnx", "onnx", 5.0), row("CS-LSTM eager", "cslstm", 30.0),
            {**row("GSTCN eager", "eager", 1.0), "batch": 16}]
    t = check_targets({"rows": rows})
    assert t[0]["path"] == "GSTCN onnx" and t[0]["met"] and t[0]["measured_ms_per_scene"] == 5.0
    assert t[1]["measured_ratio"] == 6.0 and not t[1]["met"]


def test_bench_profile_breaks_the_forward_down_by_operator(capsys):
    assert main(["bench", "profile", "--vehicles", "8", "--calls", "2"]) == 0
    text = capsys.readouterr().out
    assert "onnxruntime kernels in total" in text and "GRU" in text and "Conv" in text
