"""`gstcn bench infer` and `gstcn bench train`.

Inference: for every N (vehicles per scene) and batch size, each path is called on the same synthetic
freeway scenes (``deploy.export.example_inputs``: 6 lanes, +-100 m, 10-30 m/s), ``warmup`` times untimed
(this absorbs torch.compile's per-shape compilation) and then ``repeats`` times; the median, the 25th and
75th percentiles and the minimum of the wall time of one call are reported, per scene and per vehicle
(call time / (batch x N)), with ratios to the literal reference forward pass and to the eager model of the
same run. Memory: the peak resident memory the call adds (CPU; Linux VmHWM after resetting it) or the
peak allocated CUDA memory. The forward pass has no data-dependent branches, so timings do not depend
on the weights; an untrained model is used unless a checkpoint is given. On CPU the run also states a
compute floor for 120 vehicles (``compute_floor``), so the timings can be read against what the machine
can do at all.

Training: scenes per second of full training steps (forward, backward, Adam) of each learned model, and
the scenes per second the data loader (``collate_scenes``) delivers from a prepared dataset, so one sees
whether data preparation could ever be the bottleneck.
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ..deploy.export import example_inputs, optimize
from ..models.cv import ConstantVelocityKF
from ..models.gstcn import count_parameters
from ..models.reference import reference_forward
from ..models.registry import DISPLAY, build_model

GSTCN_BACKENDS = ("reference", "eager", "torchscript", "compile", "onnx", "onnx-parallel")
BASELINES = ("vlstm", "cslstm", "cslstm-m", "cv")
TARGET_MS_PER_SCENE = 5.3  # the paper: 0.044 ms per vehicle x 120 vehicles (GTX 1080 Ti)
TARGET_RATIO_CSLSTM = 7.0


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def _reset_peak_rss() -> bool:
    """Give freed heap memory back to the OS (glibc keeps it otherwise, hiding the next call's peak), then
    reset the kernel's peak-RSS counter (VmHWM)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _rss_kb(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_memory_mb(fn, inputs, device: str) -> float | None:
    """Extra memory one call needs at its peak (MB)."""
    with torch.no_grad():
        if device == "cuda":
            torch.cuda.synchronize()
            base = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
            fn(*inputs)
            torch.cuda.synchronize()
            return (torch.cuda.max_memory_allocated() - base) / 2 ** 20
        if not _reset_peak_rss():
            return None
        base = _rss_kb("VmRSS")
        fn(*inputs)
        peak = _rss_kb("VmHWM")
        return None if base is None or peak is None else max(0.0, (peak - base) / 1024)


def time_calls(fn, inputs, repeats: int, warmup: int, device: str) -> dict:
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    with torch.no_grad():
        for _ in range(warmup):
            fn(*inputs)
        sync()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn(*inputs)
            sync()
            ts.append(time.perf_counter() - t)
    ts = np.asarray(ts) * 1e3
    return {"median_ms": float(np.median(ts)), "p25_ms": float(np.percentile(ts, 25)),
            "p75_ms": float(np.percentile(ts, 75)), "min_ms": float(ts.min()), "repeats": len(ts)}


def per_target_inputs(model, hist, hist_mask, veh_mask):
    """CS-LSTM's published protocol: one sample per target vehicle, holding the target (first) and the
    neighbours inside its 13 x 3 grid (the model's own ``grid_cells``), each sample encoding its
    neighbours anew. [B, N, T, 2] -> [B*N, K, T, 2] (+ masks), K = 1 + most neighbours of any target."""
    B, N, T, _ = hist.shape
    nb, _, _ = model.grid_cells(hist, veh_mask)
    K = 1 + int(nb.sum(-1).max()) if N > 1 else 1
    order = torch.argsort((~nb).to(torch.int8), dim=-1, stable=True)[..., :K - 1]  # neighbours first
    idx = torch.cat([torch.arange(N, device=hist.device).view(1, N, 1).expand(B, N, 1), order], -1)  # [B, N, K]
    ok = torch.cat([veh_mask.unsqueeze(-1), nb.gather(-1, order)], -1)
    bi = torch.arange(B, device=hist.device).view(B, 1, 1)
    h = hist[bi, idx].reshape(B * N, K, T, 2)
    hm = hist_mask[bi, idx].reshape(B * N, K, T)
    return h, hm, ok.reshape(B * N, K)


class PerTarget:
    """A CS-LSTM run the published way (see :func:`per_target_inputs`); the inputs are prepared once
    outside the timed call, as the original data loader does."""

    def __init__(self, model):
        self.model = model

    def prepare(self, hist, hist_mask, veh_mask):
        return per_target_inputs(self.model, hist, hist_mask, veh_mask)

    def __call__(self, hist, hist_mask, veh_mask):
        return self.model(hist, hist_mask, veh_mask)[:, 0]


def _have(*modules) -> bool:
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in modules)


def _paths(model, backends, baselines, device, threads):
    """(label, kind, callable, parameters) for every path to time."""
    out = []
    gm = model.to(device).eval()
    n_g = count_parameters(gm)
    for be in backends:
        if be == "reference":
            out.append(("GSTCN reference (loops)", be, lambda h, hm, vm: reference_forward(gm, h, hm, vm), n_g))
        elif be.startswith("onnx") and device != "cpu":
            continue  # the onnxruntime runner here is the CPU one
        elif be.startswith("onnx") and not _have("onnxruntime", "onnx"):
            import sys

            print("skipping the ONNX path: install the export extra (pip install 'gstcn[export]')", file=sys.stderr)
            continue
        else:
            out.append((f"GSTCN {be}", be, optimize(gm, be, threads=threads), n_g))
    for arch in baselines:
        m = (ConstantVelocityKF() if arch == "cv" else build_model(arch)).to(device).eval()
        out.append((f"{DISPLAY[arch]} eager", arch, m, count_parameters(m)))
        if arch in ("cslstm", "cslstm-m"):
            out.append((f"{DISPLAY[arch]} per target (as published)", arch + "-per-target", PerTarget(m),
                        count_parameters(m)))
    return out


def bench_infer(checkpoint=None, vehicles=(10, 30, 60, 120, 240), batches=(1, 16), repeats: int = 30,
                warmup: int = 5, backends=GSTCN_BACKENDS, baselines=("vlstm", "cslstm"), device: str = "auto",
                threads: int | None = None, reference_repeats: int = 3, progress=None) -> dict:
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if threads:
        torch.set_num_threads(threads)
    if checkpoint:
        from ..training.train import load_model

        model = load_model(checkpoint)
    else:
        from ..models.gstcn import GSTCN

        torch.manual_seed(0)
        model = GSTCN().eval()
    paths = _paths(model, backends, baselines, device, threads)
    rows = []
    for n in vehicles:
        for b in batches:
            x = tuple(t.to(device) for t in example_inputs(n, b, model.cfg.hist_steps, seed=n))
            for label, kind, fn, params in paths:
                slow = kind == "reference" or kind.endswith("-per-target")
                if slow and b != 1:
                    continue  # one scene (or target) at a time by design: the per-vehicle time does not batch
                reps, warm = (reference_repeats, 1) if slow else (repeats, warmup)
                if progress:
                    progress(f"{label}: {n} vehicles, batch {b}")
                xi = fn.prepare(*x) if hasattr(fn, "prepare") else x
                t = time_calls(fn, xi, reps, warm, device)
                mem = peak_memory_mb(fn, xi, device)
                rows.append({"path": label, "kind": kind, "device": device, "vehicles": n, "batch": b,
                             "parameters": params, **t, "ms_per_scene": t["median_ms"] / b,
                             "ms_per_vehicle": t["median_ms"] / (b * n),
                             "peak_memory_mb": None if mem is None else round(mem, 2)})
    _ratios(rows)
    res = {"machine": machine(), "device": device, "checkpoint": str(checkpoint) if checkpoint else None,
           "repeats": repeats, "warmup": warmup, "rows": rows}
    if device == "cpu" and 120 in vehicles and 1 in batches:
        res["floor"] = compute_floor(model, 120, 1)
    res["targets"] = check_targets(res)
    return res


def forward_flops(model, vehicles: int, batch: int = 1) -> dict:
    """Floating-point operations of one forward pass (multiply-adds x 2), counted by PyTorch's
    ``FlopCounterMode`` on the eager model: total and per top-level module."""
    from torch.utils.flop_counter import FlopCounterMode

    x = example_inputs(vehicles, batch, model.cfg.hist_steps)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.eval()(*x)
    counts = {name: sum(ops.values()) for name, ops in counter.get_flop_counts().items()}
    # leaf modules (no counted child), grouped by the model's direct child: 'GSTCN.tde.3' -> 'tde'
    leaves = [k for k in counts if k.count(".") >= 1 and not any(o.startswith(k + ".") for o in counts)]
    per_module = {}
    for k in leaves:
        top = k.split(".")[1]
        per_module[top] = per_module.get(top, 0) + counts[k]
    rest = counter.get_total_flops() - sum(per_module.values())
    if rest:
        per_module["outside submodules"] = rest  # products written in forward, e.g. the graph convolution's A X
    return {"total": counter.get_total_flops(), "per_module": per_module}


def matmul_rate(size: int = 1024, repeats: int = 10) -> float:
    """This machine's fp32 matrix-multiply rate (GFLOP/s, median of ``repeats``) on a large square
    product with torch's threads: about the best any fp32 kernel here reaches."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    ms = time_calls(lambda: a @ b, (), repeats, 2, "cpu")["median_ms"]
    return 2 * size ** 3 / ms / 1e6


def compute_floor(model, vehicles: int = 120, batch: int = 1) -> dict:
    """Lower bounds on one forward pass on this CPU:

    * ``floor_ms``: its FLOPs at the machine's large-matrix rate (no kernel beats that rate here);
    * ``gru_recurrence_ms``: the GRUs' 2 x F sequential steps, each at least one [B*N, H] x [H, 3H]
      product, at the measured time of that product (``torch.addmm``), which no thread can start before
      the previous step ends."""
    flops = forward_flops(model, vehicles, batch)
    rate = matmul_rate()
    cfg = model.cfg
    out = {"vehicles": vehicles, "batch": batch, "mflops": round(flops["total"] / 1e6, 2),
           "mflops_per_module": {k: round(v / 1e6, 2) for k, v in flops["per_module"].items()},
           "matmul_gflops": round(rate, 1), "floor_ms": round(flops["total"] / rate / 1e6, 3)}
    if getattr(cfg, "use_gru", False):
        h = torch.randn(batch * vehicles, cfg.hidden)
        w, b = torch.randn(3 * cfg.hidden, cfg.hidden), torch.randn(3 * cfg.hidden)
        step = time_calls(lambda: torch.addmm(b, h, w.t()), (), 200, 20, "cpu")["median_ms"]
        out["gru_steps"] = 2 * cfg.fut_steps  # encoder and decoder, F steps each
        out["gru_product"] = f"[{batch * vehicles} x {cfg.hidden}] x [{cfg.hidden} x {3 * cfg.hidden}]"
        out["gru_step_ms"] = round(step, 4)
        out["gru_recurrence_ms"] = round(out["gru_steps"] * step, 3)
    return out


def _ratios(rows) -> None:
    ref = {r["vehicles"]: r["ms_per_vehicle"] for r in rows if r["kind"] == "reference"}
    eager = {(r["vehicles"], r["batch"]): r["ms_per_vehicle"] for r in rows if r["kind"] == "eager"}
    for r in rows:
        if r["vehicles"] in ref:
            r["speedup_vs_reference"] = round(ref[r["vehicles"]] / r["ms_per_vehicle"], 2)
        e = eager.get((r["vehicles"], r["batch"]))
        if e:
            r["speedup_vs_eager"] = round(e / r["ms_per_vehicle"], 2)


def check_targets(res: dict) -> list[dict]:
    """The issue's targets, evaluated on the rows of this run (batch 1, 120 vehicles)."""
    rows = [r for r in res["rows"] if r["vehicles"] == 120 and r["batch"] == 1]
    g = [r for r in rows if r["path"].startswith("GSTCN") and r["kind"] != "reference"]
    out = []
    if g:
        best = min(g, key=lambda r: r["median_ms"])
        out.append({"target": f"GSTCN, batch 1, 120 vehicles: under {TARGET_MS_PER_SCENE} ms per scene "
                              f"(0.044 ms per vehicle)", "path": best["path"],
                    "measured_ms_per_scene": round(best["median_ms"], 3),
                    "measured_ms_per_vehicle": round(best["ms_per_vehicle"], 4),
                    "met": best["median_ms"] < TARGET_MS_PER_SCENE})
        for cs in (r for r in rows if r["kind"] in ("cslstm", "cslstm-per-target")):
            ratio = cs["ms_per_vehicle"] / best["ms_per_vehicle"]
            out.append({"target": f"GSTCN at least {TARGET_RATIO_CSLSTM:g}x faster per vehicle than "
                                  f"{cs['path']}", "path": best["path"], "measured_ratio": round(ratio, 2),
                        "met": ratio >= TARGET_RATIO_CSLSTM})
    return out


def format_infer(res: dict) -> str:
    lines = ["| path | vehicles | batch | ms per call: median [p25-p75] | ms per scene | ms per vehicle | "
             "x vs reference | x vs eager | peak MB | parameters |", "|" + "---|" * 10]
    for r in res["rows"]:
        lines.append(f"| {r['path']} | {r['vehicles']} | {r['batch']} | {r['median_ms']:.3f} "
                     f"[{r['p25_ms']:.3f}-{r['p75_ms']:.3f}] | {r['ms_per_scene']:.3f} | {r['ms_per_vehicle']:.4f} | "
                     f"{r.get('speedup_vs_reference', '')} | {r.get('speedup_vs_eager', '')} | "
                     f"{'' if r['peak_memory_mb'] is None else r['peak_memory_mb']} | {r['parameters']:,} |")
    for t in res.get("targets", []):
        val = t.get("measured_ms_per_scene", t.get("measured_ratio"))
        lines.append(f"\ntarget: {t['target']}: {'met' if t['met'] else 'NOT met'} ({t['path']}: {val})")
    fl = res.get("floor")
    if fl:
        parts = ", ".join(f"{k} {v:g}" for k, v in sorted(fl["mflops_per_module"].items(), key=lambda kv: -kv[1]))
        lines.append(f"\ncompute floor, {fl['vehicles']} vehicles, batch {fl['batch']}: {fl['mflops']:g} MFLOP per "
                     f"forward ({parts}) at this machine's {fl['matmul_gflops']:g} GFLOP/s (1024x1024 fp32 matrix "
                     f"product) = {fl['floor_ms']:g} ms, before any memory traffic")
        if "gru_recurrence_ms" in fl:
            lines.append(f"GRU recurrence alone: {fl['gru_steps']} sequential {fl['gru_product']} products at "
                         f"{fl['gru_step_ms']:g} ms each (torch.addmm here) = {fl['gru_recurrence_ms']:g} ms")
    return "\n".join(lines)


def bench_train(archs=("gstcn", "vlstm", "cslstm", "cslstm-m"), batch: int = 32, vehicles: int = 15,
                steps: int = 10, warmup: int = 2, data: str | None = None, threads: int | None = None) -> dict:
    """Training steps per second (scenes/s) per model, and the data loader's scenes/s."""
    from ..training.loss import training_loss

    if threads:
        torch.set_num_threads(threads)
    rows = []
    hist, hm, vm = example_inputs(vehicles, batch, seed=1)
    full, _, _ = example_inputs(vehicles, batch, 41, seed=1)
    b = {"hist": full[:, :, :16], "fut": full[:, :, 16:], "hist_mask": hm, "veh_mask": vm,
         "fut_mask": torch.ones(batch, vehicles, 25, dtype=torch.bool)}
    for arch in archs:
        torch.manual_seed(0)
        m = build_model(arch).train()
        opt = torch.optim.Adam(m.parameters(), lr=1e-3)

        def step():
            opt.zero_grad()
            training_loss(m, b).backward()
            opt.step()
        for _ in range(warmup):
            step()
        t = time.perf_counter()
        for _ in range(steps):
            step()
        dt = (time.perf_counter() - t) / steps
        rows.append({"model": DISPLAY[arch], "batch": batch, "vehicles": vehicles, "ms_per_step": dt * 1e3,
                     "scenes_per_s": batch / dt})
    loader = None
    if data:
        from ..data.batching import collate_scenes
        from ..data.scenes import SceneDataset

        ds = SceneDataset.load(data)
        idx = np.random.default_rng(0).permutation(len(ds))
        n = min(len(ds), 200 * batch)
        t = time.perf_counter()
        for k in range(0, n, batch):
            collate_scenes(ds, idx[k:k + batch])
        dt = time.perf_counter() - t
        loader = {"data": str(data), "scenes": n, "scenes_per_s": n / dt,
                  "mean_vehicles_per_scene": float(ds.sc_n.mean())}
    return {"machine": machine(), "rows": rows, "loader": loader}


def format_train(res: dict) -> str:
    lines = ["| model | batch x vehicles | ms per step | scenes/s |", "|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['model']} | {r['batch']} x {r['vehicles']} | {r['ms_per_step']:.1f} | "
                     f"{r['scenes_per_s']:.0f} |")
    ld = res.get("loader")
    if ld:
        fastest = max(r["scenes_per_s"] for r in res["rows"])
        lines.append(f"\ndata loader on {ld['data']} ({ld['mean_vehicles_per_scene']:.1f} vehicles per scene): "
                     f"{ld['scenes_per_s']:.0f} scenes/s, {ld['scenes_per_s'] / fastest:.1f}x the fastest "
                     f"training step")
    return "\n".join(lines)


def _write(res: dict, out: str | None) -> None:
    if out:
        p = Path(out)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(res, indent=2))
        print(f"wrote {p}")


def cmd_bench_infer(a) -> int:
    import sys

    res = bench_infer(a.checkpoint, a.vehicles, a.batch, a.repeats, a.warmup, a.backends, a.baselines, a.device,
                      a.threads, progress=lambda s: print(s, file=sys.stderr, flush=True))
    m = res["machine"]
    print(f"inference on {res['device']} ({m.get('gpu', m['cpu'])}, {m['threads']} threads, torch {m['torch']}); "
          f"{res['repeats']} timed calls after {res['warmup']} warm-up calls")
    print(format_infer(res))
    _write(res, a.out)
    return 0


def cmd_bench_train(a) -> int:
    res = bench_train(a.models, a.batch, a.vehicles, a.steps, data=a.data, threads=a.threads)
    print(f"training steps on {res['machine']['cpu']} ({res['machine']['threads']} threads)")
    print(format_train(res))
    _write(res, a.out)
    return 0


def add_parsers(bsub) -> None:
    b = bsub.add_parser("infer", help="inference time per scene / vehicle: GSTCN paths and baselines")
    b.add_argument("--checkpoint", help="a trained model (timing does not depend on the weights)")
    b.add_argument("--vehicles", type=int, nargs="+", default=[10, 30, 60, 120, 240])
    b.add_argument("--batch", type=int, nargs="+", default=[1, 16], help="scenes per call (1: the online case)")
    b.add_argument("--repeats", type=int, default=30)
    b.add_argument("--warmup", type=int, default=5)
    b.add_argument("--backends", nargs="+", default=list(GSTCN_BACKENDS), choices=list(GSTCN_BACKENDS))
    b.add_argument("--baselines", nargs="*", default=["vlstm", "cslstm"], choices=list(BASELINES))
    b.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    b.add_argument("--threads", type=int, help="torch / onnxruntime intra-op threads (default: all cores)")
    b.add_argument("--out", help="write the results as JSON")
    b.set_defaults(fn=cmd_bench_infer)
    b = bsub.add_parser("profile", help="where GSTCN's inference time goes, per operator (eager, onnxruntime)")
    b.add_argument("--vehicles", type=int, default=120)
    b.add_argument("--batch", type=int, default=1)
    b.add_argument("--calls", type=int, default=20)
    b.add_argument("--threads", type=int)
    b.add_argument("--out")
    b.set_defaults(fn=cmd_bench_profile)
    b = bsub.add_parser("train", help="training scenes/s per model against the data loader's scenes/s")
    b.add_argument("--models", nargs="+", default=["gstcn", "vlstm", "cslstm", "cslstm-m"])
    b.add_argument("--batch", type=int, default=32)
    b.add_argument("--vehicles", type=int, default=15)
    b.add_argument("--steps", type=int, default=10)
    b.add_argument("--data", help="a prepared .npz to time the data loader on")
    b.add_argument("--threads", type=int)
    b.add_argument("--out")
    b.set_defaults(fn=cmd_bench_train)


def profile_operators(vehicles: int = 120, batch: int = 1, calls: int = 20, threads: int | None = None) -> dict:
    """Where the time of one GSTCN forward goes: per operator type, for eager PyTorch (torch.profiler) and
    onnxruntime (its own profiler), ms per call."""
    import collections
    import tempfile

    import onnxruntime as ort

    from ..deploy.export import export_onnx
    from ..models.gstcn import GSTCN

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    m = GSTCN().eval()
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


def cmd_bench_profile(a) -> int:
    res = profile_operators(a.vehicles, a.batch, a.calls, a.threads)
    print(f"GSTCN forward, {res['vehicles']} vehicles, batch {res['batch']}, ms per call by operator "
          f"(self time, top 12):")
    for name in ("eager_ms", "onnxruntime_ms"):
        print(f"\n{name[:-3]}:")
        for k, v in res[name].items():
            print(f"  {k:40s} {v:8.3f}")
    print(f"\nonnxruntime kernels in total: {res['onnxruntime_total_ms']} ms per call")
    _write(res, a.out)
    return 0
