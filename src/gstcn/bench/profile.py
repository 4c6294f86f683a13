"""`gstcn bench profile`: where one GSTCN forward pass spends its time, per operator type, under eager
PyTorch (torch.profiler) and onnxruntime (its own profiler)."""
from __future__ import annotations

import json
from pathlib import Path

import torch

from ..deploy.export import example_inputs


def profile_operators(vehicles: int = 120, batch: int = 1, calls: int = 20, threads: int | None = None) -> dict:
    """Where the time of one GSTCN forward goes: per operator type, for eager PyTorch (torch.profiler) and
    onnxruntime (its own profiler), ms per call."""
    import collections
    import tempfile

    import onnxruntime as ort

    from ..deploy.export import export_onnx
    from ..models.registry import build_model

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    m = build_model("gstcn").eval()
    x = example_inputs(vehicles, batch, seed=vehicles)
    out = {"vehicles": vehicles, "batch": batch, "calls": calls}
    with torch.no_grad():
        for _ in range(3):
            m(*x)
        with torch.profiler.profile() as prof:
            for _ in range(calls):
                m(*x)
    ev = sorted(((e.key, e.self_cpu_time_total / 1e3 / calls) for e in prof.key_averages()), key=lambda kv: -kv[1])
    out["eager_ms"] = {k: round(v, 3) for k, v in ev[:12]}
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(m, Path(tmp) / "m.onnx")
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = threads
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "ort")
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        feed = {"hist": x[0].numpy(), "hist_mask": x[1].numpy(), "veh_mask": x[2].numpy()}
        for _ in range(3):
            sess.run(None, feed)
        for _ in range(calls):
            sess.run(None, feed)
        trace = json.loads(Path(sess.end_profiling()).read_text())
    per_op = collections.Counter()
    for e in trace:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            per_op[e["args"].get("op_name", "?")] += e["dur"]
    n = calls + 3
    out["onnxruntime_ms"] = {k: round(v / n / 1e3, 3) for k, v in per_op.most_common(12)}
    out["onnxruntime_total_ms"] = round(sum(per_op.values()) / n / 1e3, 3)
    return out


