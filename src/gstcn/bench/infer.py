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

import numpy as np
import torch

from ..console import machine
from ..deploy.export import example_inputs, optimize
from ..errors import ConfigError
from ..models import registry
from ..models.common import apply_tilt, tilt_of
from ..models.gstcn import count_parameters
from ..models.reference import reference_forward
from ..spec import spec_of
from .common import peak_memory_mb, time_calls

GSTCN_BACKENDS = ("reference", "eager", "torchscript", "compile", "onnx", "onnx-parallel", "onnx-fused", "fused",
                  "fused-winograd", "fused-amx", "eager-bf16", "onnx-int8")
BASELINES = tuple(registry.names(baseline=True))
# the kernel paths (deploy/fused.py), their stages callable apart
FUSED = ("onnx-fused", "fused", "fused-winograd", "fused-amx")
TARGET_MS_PER_SCENE = 5.3  # the paper: 0.044 ms per vehicle x 120 vehicles (GTX 1080 Ti)
TARGET_RATIO = {"cslstm": 3.0, "cslstm-published": 5.0}  # GSTCN's per-vehicle speed-up over CS-LSTM, at least
TARGET_MEAN_DIFF_M, TARGET_RMSE_CHANGE = 0.01, 0.01  # the fastest path: within 1 cm of fp32 eager, RMSE within 1%
SCENE_MODULES = ("embed", "gcn", "gcn_act", "tde", "tde_act", "outside submodules")  # GSTCN.scene_stage


class Published:
    """CS-LSTM as its published code runs: all targets of a scene in one batch, every target's neighbours
    stacked and encoded anew for it, scattered into its grid, only the targets decoded
    (``CSLSTM.forward_published``). The batch is built outside the timed call, as the original data loader
    builds it."""

    def __init__(self, model):
        self.model = model

    def prepare(self, hist, hist_mask, veh_mask):
        return self.model.published_inputs(hist, hist_mask, veh_mask)

    def __call__(self, *published):
        return self.model.forward_published(*published)


def _paths(model, backends, baselines, device, threads, calibration=None, skipped=None):
    """(label, kind, callable, parameters) for every path to time; paths this machine cannot run are
    listed in ``skipped`` with the reason."""
    from ..deploy.export import available

    out = []
    gm = model.to(device).eval()
    n_g = count_parameters(gm)
    for be in backends:
        ok, why = available(be) if be != "reference" else (True, "")
        if be == "reference":
            out.append(("GSTCN reference (loops)", be, lambda h, hm, vm: reference_forward(gm, h, hm, vm), n_g))
        elif (be.startswith("onnx") or be.endswith("bf16")) and device != "cpu":
            continue  # the onnxruntime runner and the bf16 autocast path here are the CPU ones
        elif not ok:
            if skipped is not None:
                skipped.append({"path": f"GSTCN {be}", "why": why})
            continue
        else:
            label = {"eager-bf16": "GSTCN eager bf16 (autocast)", "onnx-int8": "GSTCN onnx int8 (QDQ, static)",
                     "onnx-fused": "GSTCN onnx TDE + fused kernels", "fused": "GSTCN fused kernels (TDE too)",
                     "fused-winograd": "GSTCN fused kernels, TDE by Winograd F(4,3) rows",
                     "fused-amx": "GSTCN fused kernels, TDE and GRU products on AMX (split bf16)"}
            out.append((label.get(be, f"GSTCN {be}"), be, optimize(gm, be, threads=threads, calibration=calibration),
                        n_g))
    for arch in baselines:
        m = registry.build_model(arch, spec=spec_of(model)).to(device).eval()
        out.append((f"{registry.display(arch)} eager", arch, m, count_parameters(m)))
        if hasattr(m, "forward_published"):  # a social-grid model (CS-LSTM): also as its code runs it
            out.append((f"{registry.display(arch)} as published (targets batched, neighbours re-encoded)",
                        arch + "-published", Published(m), count_parameters(m)))
    return out


def bench_infer(checkpoint=None, vehicles=(10, 30, 60, 120, 240), batches=(1, 16), repeats: int = 30,
                warmup: int = 5, backends=GSTCN_BACKENDS, baselines=("vlstm", "cslstm"), device: str = "auto",
                threads: int | None = None, reference_repeats: int = 3, progress=None, data=None,
                throughput_batches=(1, 16, 64), accuracy_scenes: int | None = None) -> dict:
    """Time every path (module docstring). With ``data`` (a prepared .npz of real scenes) the int8 path is
    calibrated on its train scenes, every GSTCN path's accuracy is measured on its test split against fp32
    eager, and the throughput mode runs on its test split."""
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
    ds = None
    if data is not None and device != "cpu":
        raise ConfigError("--data (accuracy, int8 calibration, throughput) runs on the CPU here; add --device cpu")
    if any(b < 1 for b in throughput_batches) or (accuracy_scenes is not None and accuracy_scenes < 1):
        raise ConfigError(f"--throughput-batches {list(throughput_batches)} and --accuracy-scenes "
                          f"{accuracy_scenes} must be at least 1")
    if data is not None:
        from ..data.scenes import SceneDataset
        from .realdata import calibration_batches

        ds = SceneDataset.load(data)
        if ds.spec != spec:
            raise ValueError(f"{data}: scenes of spec {ds.spec}, the model reads {spec}")
    skipped: list[dict] = []
    paths = _paths(model, backends, baselines, device, threads,
                   calibration=calibration_batches(ds) if ds is not None and "onnx-int8" in backends else None,
                   skipped=skipped)
    rows = []
    for n in vehicles:
        for b in batches:
            x = tuple(t.to(device) for t in example_inputs(n, b, spec, seed=n))
            for label, kind, fn, params in paths:
                slow = kind == "reference"
                if (slow or kind.endswith("-published")) and b != 1:
                    continue  # one scene at a time: the loop by design, the published form per scene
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
           "repeats": repeats, "warmup": warmup, "rows": rows, "skipped": skipped}
    if device == "cpu" and 120 in vehicles and 1 in batches:
        res["floor"] = compute_floor(model, 120, 1)
        gstcn_paths = [p for p in paths if p[0].startswith("GSTCN") and p[1] != "reference"]
        res["stages"] = stage_times(model, gstcn_paths, res["floor"], repeats, warmup)
        best = _fastest(rows)
        if best is not None:
            fn = next(p[2] for p in gstcn_paths if p[0] == best["path"])
            x = example_inputs(120, 1, spec, seed=120)
            res["floor_paired"] = {"path": best["path"], **paired_floor(
                fn, fn.prepare(*x) if hasattr(fn, "prepare") else x, res["floor"]["mflops"])}
        for r in rows:
            if r["vehicles"] == 120 and r["batch"] == 1 and r["path"].startswith("GSTCN"):
                r["x_floor"] = round(r["median_ms"] / res["floor"]["floor_ms"], 2)
    if ds is not None:
        from .realdata import path_accuracy, throughput

        g = [(label, kind, fn) for label, kind, fn, _ in paths if label.startswith("GSTCN") and kind != "reference"]
        if progress:
            progress("accuracy on the test split")
        res["accuracy"] = path_accuracy(g, ds, model, limit=accuracy_scenes)
        res["data"] = str(data)
        fastest = _fastest(rows)
        tp = [p for p in g if p[1] in ("eager", "onnx") or (fastest and p[0] == fastest["path"])]
        if progress:
            progress("throughput on the test split")
        res["throughput"] = throughput(tp, ds, throughput_batches)
    res["targets"] = check_targets(res)
    return res


def _fastest(rows):
    g = [r for r in rows if r["vehicles"] == 120 and r["batch"] == 1 and r["path"].startswith("GSTCN")
         and r["kind"] != "reference"]
    return min(g, key=lambda r: r["median_ms"]) if g else None


def stage_times(model, paths, floor: dict, repeats: int, warmup: int, vehicles: int = 120) -> list[dict]:
    """Where the time of one 120-vehicle scene goes, per stage, against the floor of that stage (its FLOPs
    at the machine's matrix rate): the scene stage (embedding, graph convolution, TDE) and the vehicle stage
    (GRUs, output layer). Only paths whose stages can be called apart are split (eager, bf16 eager, the
    ONNX file cut into its stages, onnx-fused's stages) or timed inside the pass (fused, fused-amx: clock
    stamps at the barriers between the stages); the others are timed whole in the main table. A calibrated
    model's jitter tilt (``models.common.JitterTilt``) comes after both stages: its time is a column of its own
    (``tilt_ms``; None without a tilt), the eager path's in torch inside its forward pass, the others' the
    deployed NumPy post-step (``apply_tilt``)."""
    x = example_inputs(vehicles, 1, spec_of(model), seed=vehicles)
    tilt = tilt_of(model)
    if tilt is not None:
        with torch.no_grad():
            params = model(*x)
        t_tilt = {"torch": time_calls(tilt, (params, x[0], x[1]), repeats, warmup, "cpu")["median_ms"],
                  "numpy": time_calls(lambda p, h, m: apply_tilt(model, p, h, m), (params, x[0], x[1]), repeats,
                                      warmup, "cpu")["median_ms"]}
    per = floor["mflops_per_module"]
    scene_mflops = sum(v for k, v in per.items() if k in SCENE_MODULES)
    vehicle_mflops = sum(v for k, v in per.items() if k not in SCENE_MODULES)
    rate = floor["matmul_gflops"]
    out = []
    with torch.no_grad():
        for label, kind, fn in ((p[0], p[1], p[2]) for p in paths):
            if kind in ("eager", "eager-bf16"):
                obj = model if kind == "eager" else fn
                seq, tail = obj.scene_stage(*x), obj.tail(*x)
                t_s = time_calls(obj.scene_stage, x, repeats, warmup, "cpu")["median_ms"]
                t_v = time_calls(obj.vehicle_stage, (seq, tail), repeats, warmup, "cpu")["median_ms"]
            elif kind in ("fused", "fused-winograd", "fused-amx"):  # one pass in C++: its stages timed inside it
                for _ in range(warmup):
                    fn.stage_times(*x)
                times = np.array([fn.stage_times(*x) for _ in range(repeats)])
                t_s, t_v = (float(v) for v in np.median(times, axis=0))
            elif kind in FUSED or (kind == "onnx-parallel" and getattr(fn, "workers", 1) > 1):
                # cut in two
                feats = fn.run_scene(*x)
                t_s = time_calls(fn.run_scene, x, repeats, warmup, "cpu")["median_ms"]
                t_v = time_calls(fn.run_vehicles, feats, repeats, warmup, "cpu")["median_ms"]
            else:
                continue
            fs, fv = scene_mflops / rate, vehicle_mflops / rate  # ms (MFLOP / GFLOP/s)
            out.append({"path": label, "kind": kind, "scene_ms": t_s, "scene_floor_ms": fs, "scene_x_floor": t_s / fs,
                        "vehicle_ms": t_v, "vehicle_floor_ms": fv, "vehicle_x_floor": t_v / fv,
                        "tilt_ms": None if tilt is None else t_tilt["torch" if kind == "eager" else "numpy"],
                        "scene_mflops": scene_mflops, "vehicle_mflops": vehicle_mflops})
    return out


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


def paired_floor(fn, inputs, mflops: float, blocks: int = 21, calls: int = 10, matmuls: int = 3) -> dict:
    """The path's multiple of the floor read in pairs: ``blocks`` blocks, each ``calls`` calls of the path
    right beside ``matmuls`` of the 1024 x 1024 products the floor's rate is measured on (the order alternating
    from block to block), one ratio per block, the median over blocks reported. On a machine whose speed moves
    between moments (the matrix rate of the floor has moved by 2x between runs on these machines) the main
    table's ratio divides a path's time by a rate measured minutes apart; each pair here sees the same moment."""
    ratios, path_ms, floor_ms = [], [], []
    for k in range(blocks):
        order = (0, 1) if k % 2 == 0 else (1, 0)
        for which in order:
            if which == 0:
                t = time_calls(fn, inputs, calls, 1, "cpu")["median_ms"]
            else:
                f = mflops / matmul_rate(repeats=matmuls)  # MFLOP / GFLOP/s = ms
        path_ms.append(t)
        floor_ms.append(f)
        ratios.append(t / f)
    q = np.percentile(ratios, [25, 50, 75])
    return {"blocks": blocks, "calls": calls, "x_floor_median": round(float(q[1]), 3),
            "x_floor_p25": round(float(q[0]), 3), "x_floor_p75": round(float(q[2]), 3),
            "blocks_at_or_below": int(sum(r <= 1.0 for r in ratios)),
            "path_ms_median": round(float(np.median(path_ms)), 4),
            "floor_ms_median": round(float(np.median(floor_ms)), 4)}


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
    """The issues' targets, evaluated on the rows of this run (batch 1, 120 vehicles)."""
    rows = [r for r in res["rows"] if r["vehicles"] == 120 and r["batch"] == 1]
    best = _fastest(res["rows"])
    out = []
    if best is None:
        return out
    out.append({"target": f"GSTCN, batch 1, 120 vehicles: under {TARGET_MS_PER_SCENE} ms per scene "
                          f"(0.044 ms per vehicle)", "path": best["path"],
                "measured": round(best["median_ms"], 3), "met": best["median_ms"] < TARGET_MS_PER_SCENE})
    fl = res.get("floor")
    if fl:
        acc = {a["path"]: a for a in res.get("accuracy", [])}.get(best["path"])
        accurate = acc is not None and acc["max_mean_diff_m"] <= TARGET_MEAN_DIFF_M \
            and acc["worst_rmse_change"] <= TARGET_RMSE_CHANGE
        out.append({"target": f"the fastest GSTCN path at or below the fp32 compute floor ({fl['floor_ms']:g} ms) "
                              f"with means within {100 * TARGET_MEAN_DIFF_M:g} cm of fp32 eager and test RMSE "
                              f"within {100 * TARGET_RMSE_CHANGE:g}% (accuracy: --data)", "path": best["path"],
                    "measured": f"{best['median_ms']:.3f} ms = {best['median_ms'] / fl['floor_ms']:.2f}x the floor"
                                + (f", {acc['max_mean_diff_m']:.2g} m, RMSE {100 * acc['worst_rmse_change']:.2f}%"
                                   if acc else ", accuracy not measured"),
                    "met": best["median_ms"] <= fl["floor_ms"] and accurate})
        fp = res.get("floor_paired")
        if fp and fp["path"] == best["path"]:
            out.append({"target": "the same, read in pairs (the median over blocks of the path's time beside a "
                                  "matrix rate measured at that moment; paired_floor)", "path": best["path"],
                        "measured": f"{fp['x_floor_median']:.2f}x [{fp['x_floor_p25']:.2f}-{fp['x_floor_p75']:.2f}]",
                        "met": fp["x_floor_median"] <= 1.0 and accurate})
    for cs in (r for r in rows if r["kind"] in TARGET_RATIO):
        ratio = cs["ms_per_vehicle"] / best["ms_per_vehicle"]
        want = TARGET_RATIO[cs["kind"]]
        out.append({"target": f"GSTCN at least {want:g}x faster per vehicle than {cs['path']}", "path": best["path"],
                    "measured": round(ratio, 2), "met": ratio >= want})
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
        lines.append(f"\ntarget: {t['target']}: {'met' if t['met'] else 'NOT met'} ({t['path']}: {t['measured']})")
    for sk in res.get("skipped", []):
        lines.append(f"\nskipped {sk['path']}: {sk['why']}")
    fl = res.get("floor")
    if fl:
        parts = ", ".join(f"{k} {v:g}" for k, v in sorted(fl["mflops_per_module"].items(), key=lambda kv: -kv[1]))
        lines.append(f"\ncompute floor, {fl['vehicles']} vehicles, batch {fl['batch']}: {fl['mflops']:g} MFLOP per "
                     f"forward ({parts}) at this machine's {fl['matmul_gflops']:g} GFLOP/s (1024x1024 fp32 matrix "
                     f"product) = {fl['floor_ms']:g} ms, before any memory traffic")
        if "gru_recurrence_ms" in fl:
            lines.append(f"GRU recurrence alone: {fl['gru_steps']} sequential {fl['gru_product']} products at "
                         f"{fl['gru_step_ms']:g} ms each (torch.addmm here) = {fl['gru_recurrence_ms']:g} ms")
        fx = [r for r in res["rows"] if "x_floor" in r]
        if fx:
            lines.append("\n120 vehicles, batch 1, against the floor: " + "; ".join(
                f"{r['path']} {r['x_floor']:g}x" for r in sorted(fx, key=lambda r: r["x_floor"])))
        fp = res.get("floor_paired")
        if fp:
            lines.append(f"the fastest path against the floor in pairs ({fp['blocks']} blocks of {fp['calls']} calls, "
                         f"each beside its own matrix-rate measurement): {fp['path']} {fp['x_floor_median']:g}x "
                         f"[{fp['x_floor_p25']:g}-{fp['x_floor_p75']:g}] (median {fp['path_ms_median']:g} ms against "
                         f"{fp['floor_ms_median']:g} ms), at or below the floor in {fp['blocks_at_or_below']} of "
                         f"{fp['blocks']} blocks")
    if res.get("stages"):
        tilted = any(r.get("tilt_ms") is not None for r in res["stages"])
        lines += ["\nper stage, 120 vehicles, batch 1 (floor: the stage's FLOPs at the matrix rate above"
                  + ("; the jitter tilt after both, without a floor" if tilted else "") + "):",
                  "| path | scene stage ms (x its floor) | vehicle stage ms (x its floor) |"
                  + (" jitter tilt ms |" if tilted else ""), "|---|---|---|" + ("---|" if tilted else "")]
        for r in res["stages"]:
            lines.append(f"| {r['path']} | {r['scene_ms']:.3f} ({r['scene_x_floor']:.1f}x of "
                         f"{r['scene_floor_ms']:.3f}) | {r['vehicle_ms']:.3f} ({r['vehicle_x_floor']:.1f}x of "
                         f"{r['vehicle_floor_ms']:.3f}) |"
                         + ((" - |" if r.get("tilt_ms") is None else f" {r['tilt_ms']:.3f} |") if tilted else ""))
    if res.get("accuracy"):
        from .realdata import format_accuracy

        lines += [f"\naccuracy on the test split of {res['data']} ({res['accuracy'][0]['scenes']} scenes, one per "
                  f"call):", format_accuracy(res["accuracy"])]
    if res.get("throughput"):
        from .realdata import format_throughput

        lines += ["\nthroughput mode (offline: the test split, many scenes per call, padded per batch):",
                  format_throughput(res["throughput"])]
    return "\n".join(lines)


