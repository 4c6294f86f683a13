"""`gstcn bench infer`: inference time per scene and per vehicle, GSTCN's paths and the baselines side by side.

For every N (vehicles per scene) and batch size, each path is called on the same synthetic freeway scenes
(``deploy.export.example_inputs`` for the model's scene spec: 6 lanes, +- the spec's range, 10-30 m/s),
``warmup`` times untimed (this absorbs torch.compile's per-shape compilation) and then ``repeats`` times;
the median, the 25th and 75th percentiles and the minimum of the wall time of one call are reported, per
scene and per vehicle (call time / (batch x N)), with ratios to the literal reference forward pass and to
the eager model of the same run. Memory: the peak resident memory the call adds (CPU; Linux VmHWM after
resetting it) or the peak allocated CUDA memory. The forward pass has no data-dependent branches, so
timings do not depend on the weights; an untrained model is used unless a checkpoint is given. On CPU the
run also states a compute floor for 120 vehicles (``compute_floor``), so the timings can be read against
what the machine can do at all.
"""
from __future__ import annotations

import torch

from ..console import machine
from ..deploy.export import example_inputs, optimize
from ..models import registry
from ..models.gstcn import count_parameters
from ..models.reference import reference_forward
from ..spec import spec_of
from .common import peak_memory_mb, time_calls

GSTCN_BACKENDS = ("reference", "eager", "torchscript", "compile", "onnx", "onnx-parallel")
BASELINES = tuple(registry.names(baseline=True))
TARGET_MS_PER_SCENE = 5.3  # the paper: 0.044 ms per vehicle x 120 vehicles (GTX 1080 Ti)
TARGET_RATIO_CSLSTM = 7.0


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
        m = registry.build_model(arch, spec=spec_of(model)).to(device).eval()
        out.append((f"{registry.display(arch)} eager", arch, m, count_parameters(m)))
        if hasattr(m, "grid_cells"):  # a social-grid model (CS-LSTM): also as its code runs it
            out.append((f"{registry.display(arch)} per target (as published)", arch + "-per-target", PerTarget(m),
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
        from ..models.checkpoint import load_model

        model = load_model(checkpoint)
    else:
        torch.manual_seed(0)
        model = registry.build_model("gstcn").eval()
    spec = spec_of(model)
    paths = _paths(model, backends, baselines, device, threads)
    rows = []
    for n in vehicles:
        for b in batches:
            x = tuple(t.to(device) for t in example_inputs(n, b, spec, seed=n))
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

    x = example_inputs(vehicles, batch, spec_of(model))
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


