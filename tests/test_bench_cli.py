"""`gstcn bench infer/train`, `gstcn export`, `gstcn replay` end to end on tiny synthetic data."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gstcn.cli import main


def test_bench_infer_reports_every_path_and_ratios(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "infer", "--vehicles", "4", "12", "--batch", "1", "2", "--repeats", "2", "--warmup", "1",
                 "--backends", "reference", "eager", "torchscript", "onnx", "onnx-parallel",
                 "--baselines", "vlstm", "cslstm",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| GSTCN onnx | 12 | 1 |" in text
    assert "target:" not in text  # the targets are stated for 120 vehicles only, not measured here
    res = json.loads(out.read_text())
    rows = res["rows"]
    paths = {r["path"] for r in rows}
    assert {"GSTCN reference (loops)", "GSTCN eager", "GSTCN torchscript", "GSTCN onnx", "GSTCN onnx-parallel",
            "V-LSTM eager",
            "CS-LSTM eager", "CS-LSTM as published (targets batched, neighbours re-encoded)"} <= paths
    for r in rows:
        assert r["median_ms"] > 0 and r["p25_ms"] <= r["median_ms"] <= r["p75_ms"]
        assert r["ms_per_vehicle"] == pytest.approx(r["median_ms"] / (r["batch"] * r["vehicles"]))
        assert "speedup_vs_reference" in r  # the reference ran for every vehicle count
    assert not any(r["kind"] in ("reference", "cslstm-published") and r["batch"] > 1 for r in rows)
    assert res["machine"]["threads"] >= 1


def test_bench_infer_on_real_scenes_reports_stages_accuracy_throughput_and_targets(tiny_data, tmp_path, capsys):
    """At 120 vehicles the run splits the time per stage against each stage's floor; with --data it
    calibrates int8 on train scenes, scores every GSTCN path against fp32 eager on test scenes and runs
    the throughput mode; the targets are stated with what was measured."""
    from gstcn.deploy.export import available

    _, npz, _ = tiny_data
    out = tmp_path / "bench.json"
    backends = ["eager", "onnx-parallel", "onnx-fused", "fused", "fused-winograd", "fused-amx", "eager-bf16",
                "onnx-int8"]
    assert main(["bench", "infer", "--vehicles", "120", "--batch", "1", "--repeats", "2", "--warmup", "1",
                 "--backends", *backends, "--baselines", "cslstm", "--data", str(npz), "--device", "cpu",
                 "--throughput-batches", "1", "4", "--accuracy-scenes", "6", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    res = json.loads(out.read_text())
    ran = {r["kind"] for r in res["rows"]}
    for be in backends:
        assert (be in ran) == available(be)[0], be
        assert (be in ran) or any(be in s["path"] for s in res["skipped"])
    stages = {s["kind"]: s for s in res["stages"]}
    assert "eager" in stages and ("onnx-parallel" in stages) == (res["machine"]["threads"] > 1)
    for be in ("onnx-fused", "fused", "fused-winograd", "fused-amx"):
        assert (be in stages) == available(be)[0], be
    for s in stages.values():
        assert s["scene_ms"] > 0 and s["vehicle_ms"] > 0 and s["scene_x_floor"] > 0
        assert s["scene_floor_ms"] + s["vehicle_floor_ms"] == pytest.approx(res["floor"]["floor_ms"], rel=0.05)
    assert all("x_floor" in r for r in res["rows"] if r["path"].startswith("GSTCN"))
    acc = {a["kind"]: a for a in res["accuracy"]}
    assert acc["eager"]["max_mean_diff_m"] == 0 and acc["eager"]["worst_rmse_change"] == 0
    assert acc["onnx-parallel"]["max_mean_diff_m"] < 1e-4 and acc["onnx-parallel"]["scenes"] == 6
    for be in ("onnx-fused", "fused", "fused-winograd"):
        if be in acc:
            assert acc[be]["max_mean_diff_m"] < 1e-4 and acc[be]["worst_rmse_change"] < 1e-4
    tp = res["throughput"]
    assert {r["batch_scenes"] for r in tp} == {1, 4} and all(r["scenes_per_s"] > 0 for r in tp)
    assert all(r["padding_waste"] == 0 for r in tp if r["batch_scenes"] == 1)
    waste = {(r["order"], r["batch_scenes"]): r["padding_waste"] for r in tp}
    assert waste[("sorted by vehicles", 4)] <= waste[("as split", 4)]
    fp = res["floor_paired"]
    g = [r for r in res["rows"] if r["path"].startswith("GSTCN")]
    assert fp["path"] == min(g, key=lambda r: r["median_ms"])["path"]
    assert fp["x_floor_median"] > 0 and "in pairs" in text
    targets = [t["target"] for t in res["targets"]]
    assert any("in pairs" in t for t in targets)
    assert any("compute floor" in t for t in targets) and any("as published" in t for t in targets)
    assert "per stage" in text and "throughput mode" in text and "accuracy on the test split" in text


def test_forward_flops_match_a_hand_count_and_bound_the_time():
    from gstcn.bench.infer import compute_floor, forward_flops
    from gstcn.models.gstcn import GSTCN

    m = GSTCN().eval()
    N, T, F, C, H = 30, 16, 25, 32, 32
    hand = {"embed": 2 * C * T * N, "gcn": C * C * T * N, "outside submodules": T * N * N * C,  # A_hat X
            "tde": 9 * C * N * (T * F + 4 * F * F), "encoder": N * F * (C * 3 * H + H * 3 * H),
            "decoder": N * F * 2 * H * 3 * H, "head": N * F * H * 5}  # multiply-adds
    got = forward_flops(m, N)
    assert got["per_module"] == {k: 2 * v for k, v in hand.items()}
    assert got["total"] == 2 * sum(hand.values())
    fl = compute_floor(m, N)
    assert fl["matmul_gflops"] > 0 and fl["floor_ms"] == pytest.approx(fl["mflops"] / fl["matmul_gflops"], rel=0.01)
    assert fl["gru_steps"] == 50 and fl["gru_product"] == "[30 x 32] x [32 x 96]"
    assert fl["gru_recurrence_ms"] == pytest.approx(50 * fl["gru_step_ms"], rel=0.01)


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
    assert "(within the 0.0001 m / 0.01% tolerances)" in capsys.readouterr().out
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
    one = json.loads(capsys.readouterr().out)
    assert one["frames"] == 10
    # its per-vehicle stage on two threads: the same predictions
    assert main(["replay", str(raw), "--onnx", str(tmp_path / "m.onnx"), "--seconds", "2", "--hz", "5",
                 "--workers", "2"]) == 0
    two = json.loads(capsys.readouterr().out)
    assert two["rmse_m"] == pytest.approx(one["rmse_m"], abs=1e-4)
    with pytest.raises(SystemExit, match="give --onnx"):
        main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--workers", "2"])
    # a rate that is not the tracks' 10 Hz or a whole fraction of it is refused, not fed at another
    for hz in ("0", "-5", "20", "3"):
        assert main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--seconds", "2", "--hz", hz]) == 2
        assert f"--hz {float(hz):g}: frames are fed at the tracks' 10 Hz or a whole fraction" in capsys.readouterr().err
    # the whole frame as one graph: the same frames, reported as such
    assert main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--seconds", "2", "--hz", "2.5",
                 "--neighbourhood", "frame"]) == 0
    graph = json.loads(capsys.readouterr().out)
    assert graph["neighbourhood"] == "frame" and graph["hz"] == 2.5 and graph["frames"] == 5
    # a checkpoint on another inference path: the fused kernels give the eager model's errors
    from gstcn.deploy.export import available

    assert main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--seconds", "2", "--hz", "5"]) == 0
    eager = json.loads(capsys.readouterr().out)
    if available("fused")[0]:
        assert main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--seconds", "2", "--hz", "5",
                     "--backend", "fused", "--threads", "2"]) == 0
        fast = json.loads(capsys.readouterr().out)
        assert fast["frames"] == eager["frames"] and fast["rmse_m"] == pytest.approx(eager["rmse_m"], abs=1e-4)
    with pytest.raises(SystemExit, match="choose from"):
        main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--backend", "fastest"])
    with pytest.raises(SystemExit, match="runs in onnxruntime as it is"):
        main(["replay", str(raw), "--onnx", str(tmp_path / "m.onnx"), "--backend", "fused"])


def test_targets_are_judged_on_the_120_vehicle_batch_1_rows():
    from gstcn.bench.infer import check_targets

    def row(path, kind, ms):
        return {"path": path, "kind": kind, "vehicles": 120, "batch": 1, "median_ms": ms, "ms_per_vehicle": ms / 120}
    rows = [row("GSTCN eager", "eager", 9.0), row("GSTCN onnx", "onnx", 5.0), row("CS-LSTM eager", "cslstm", 30.0),
            row("CS-LSTM as published", "cslstm-published", 20.0), {**row("GSTCN eager", "eager", 1.0), "batch": 16}]
    floor = {"floor_ms": 6.0}
    acc = [{"path": "GSTCN onnx", "max_mean_diff_m": 2e-5, "worst_rmse_change": 0.0}]
    t = {x["target"].split(" (")[0][:40]: x for x in check_targets({"rows": rows, "floor": floor, "accuracy": acc})}
    assert len(t) == 4
    speed, at_floor, one_pass, published = t.values()
    assert speed["path"] == "GSTCN onnx" and speed["met"] and speed["measured"] == 5.0
    assert at_floor["met"]  # 5 ms under a 6 ms floor, 2e-5 m and 0% from eager
    assert one_pass["measured"] == 6.0 and one_pass["met"]  # at least 3x the one-pass CS-LSTM
    assert published["measured"] == 4.0 and not published["met"]  # at least 5x the published form
    far = check_targets({"rows": rows, "floor": floor, "accuracy": [{**acc[0], "max_mean_diff_m": 0.02}]})
    assert not far[1]["met"]  # 2 cm from eager: fast is not enough
    assert not check_targets({"rows": rows, "floor": floor})[1]["met"]  # accuracy not measured: not met
    # the pair reading is a second line, judged on its own median
    paired = {"path": "GSTCN onnx", "x_floor_median": 1.1, "x_floor_p25": 0.9, "x_floor_p75": 1.3}
    both = check_targets({"rows": rows, "floor": floor, "accuracy": acc, "floor_paired": paired})
    assert len(both) == 5 and both[1]["met"] and "in pairs" in both[2]["target"] and not both[2]["met"]
    assert both[2]["measured"] == "1.10x [0.90-1.30]"
    paired["x_floor_median"] = 0.9
    ok = check_targets({"rows": rows, "floor": floor, "accuracy": acc, "floor_paired": paired})
    assert ok[2]["met"]


def test_paired_floor_reads_the_floors_own_product_as_about_one_floor():
    """A 'path' that is the very product the floor's rate is measured on sits at about 1x the floor."""
    import torch

    from gstcn.bench.infer import paired_floor

    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    fp = paired_floor(lambda: a @ b, (), 2 * 1024 ** 3 / 1e6, blocks=5, calls=3, matmuls=3)
    assert fp["blocks"] == 5 and 0 <= fp["blocks_at_or_below"] <= 5
    assert fp["x_floor_p25"] <= fp["x_floor_median"] <= fp["x_floor_p75"]
    assert 0.5 < fp["x_floor_median"] < 2.0
    assert fp["floor_ms_median"] > 0 and fp["path_ms_median"] > 0


def test_bench_profile_breaks_the_forward_down_by_operator(capsys):
    assert main(["bench", "profile", "--vehicles", "8", "--calls", "2"]) == 0
    text = capsys.readouterr().out
    assert "onnxruntime kernels in total" in text and "GRU" in text and "Conv" in text


def test_bench_evaluate_times_every_report_row(tiny_data, tiny_checkpoint, tmp_path, capsys):
    """One row per row of `gstcn evaluate`'s report, a model with modes twice (its "(mixture)" row too),
    and the estimate for the whole split from the timed scenes."""
    import torch

    from gstcn.bench.evaluate import bench_evaluate
    from gstcn.models.registry import build_model

    _, npz, ds = tiny_data
    torch.manual_seed(0)
    res = bench_evaluate({"cs": build_model("cslstm-m", spec=ds.spec), "cv": build_model("cv", spec=ds.spec)}, ds,
                         scenes=8, k=2, by_history=True)
    assert [r["model"] for r in res["rows"]] == ["cs", "cs (mixture)", "cv"]
    n = len(ds.indices("test"))
    for r in res["rows"]:
        assert r["scenes"] == min(8, n) and r["s_per_1000_scenes"] > 0 and r["forward_s_per_1000_scenes"] > 0
        assert 0 <= r["scoring_share"] < 1
        assert r["split_estimate_min"] == pytest.approx(r["s_per_1000_scenes"] * n / 1000 / 60)
    out = tmp_path / "be.json"
    assert main(["bench", "evaluate", "--checkpoint", str(tiny_checkpoint), "--data", str(npz), "--scenes", "4",
                 "--samples", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| CV (Kalman) |" in text and f"whole test split ({n} scenes)" in text
    assert len(json.loads(out.read_text())["rows"]) == 3  # GSTCN and the two CVs
    with pytest.raises(ValueError, match="--scenes 0"):
        bench_evaluate({"cv": build_model("cv", spec=ds.spec)}, ds, scenes=0)


def test_a_busy_machine_gets_a_thread_warning_where_the_threads_would_not_fit(monkeypatch, tiny_data, capsys):
    """Two jobs on torch's default threads each ran up to ten times slower (README, Performance): a long
    command warns where the load and its threads exceed the cores, and is silent on an idle machine, where
    its threads fit, or where OMP_NUM_THREADS says what the user chose."""
    import os

    import torch

    from gstcn.console import busy_cores_hint

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.9, 1.5, 1.2))
    hint = busy_cores_hint()
    assert "load 1.9 on 2 cores" in hint and "OMP_NUM_THREADS=1" in hint
    _, npz, _ = tiny_data
    assert main(["evaluate", "--checkpoint", "nope.ckpt", "--data", str(npz)]) == 2  # fails after the warning
    assert "the machine is busy" in capsys.readouterr().err
    monkeypatch.setattr(os, "getloadavg", lambda: (0.2, 0.2, 0.2))
    assert busy_cores_hint() is None  # idle
    monkeypatch.setattr(os, "getloadavg", lambda: (1.2, 1.0, 1.0))
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert busy_cores_hint() is None  # the threads fit beside the load
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert busy_cores_hint() is None  # chosen
    monkeypatch.delenv("OMP_NUM_THREADS")
    monkeypatch.setattr(torch, "get_num_threads", lambda: 1)
    assert busy_cores_hint() is None  # one thread shares nothing


def test_replay_reads_a_commonroad_file_as_prepare_would(tiny_checkpoint, capsys):
    """replay takes prepare's --road-frame / --lanes, so a model is replayed in its training data's frame:
    the frame's lanes (and so the truth the errors are scored against) follow the flag, and the output
    says how the file was read."""
    from conftest import COMMONROAD_DIR, need

    path = need(COMMONROAD_DIR / "USA_US101-13_1_T-1.xml")
    out = {}
    for frame in ("frenet", "rigid"):
        assert main(["replay", str(path), "--checkpoint", str(tiny_checkpoint), "--seconds", "4", "--hz", "5",
                     "--road-frame", frame, "--lanes", "lanelets"]) == 0
        out[frame] = json.loads(capsys.readouterr().out)
        assert out[frame]["road_frame"] == frame and out[frame]["lanes"] == "lanelets"
        assert out[frame]["frames"] == 20 and np.isfinite(out[frame]["rmse_m"]["1s"])
    assert out["frenet"]["vehicles_per_frame"] == out["rigid"]["vehicles_per_frame"]  # the same vehicles
    with pytest.raises(SystemExit):
        main(["replay", str(path), "--checkpoint", str(tiny_checkpoint), "--road-frame", "curvy"])
