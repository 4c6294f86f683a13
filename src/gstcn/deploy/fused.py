"""``onnx-fused``: GSTCN with the package's small C++ kernels around onnxruntime's convolutions.

Where the time of one forward pass goes in the library paths (``gstcn bench profile``): the TDE's 3x3
convolutions are dense arithmetic that onnxruntime does well; the rest is many small operators whose call
overhead outweighs their arithmetic. The per-vehicle stage (GRU encoder, GRU decoder, output layer) is
2 x 25 sequential steps on small [vehicles x 32] states (onnxruntime's GRU, one thread, about 47 us a step
at 120 vehicles; PyTorch's about as slow); the spatial part of the scene stage (features, embedding,
adjacency, graph convolution) is about 25 element-wise operators on [T x N x N] tensors. So this path runs

  1. ``spatial_stage`` (``kernels/fused.cpp``): per time step, features, embedding, the adjacency built
     on the fly and the graph convolution, on ``workers`` threads over the time steps;
  2. ``GSTCN.temporal_stage`` (the TDE) exported to ONNX and run by onnxruntime (``threads``);
  3. ``tail_stage`` (``kernels/fused.cpp``): ``GSTCN.tail``, the means' constant-velocity base;
  4. ``vehicle_stage`` and ``params_stage`` (``kernels/fused.cpp``): each vehicle's whole recurrence in one
     loop, its state and the weights in cache, then ``to_params``, on ``workers`` threads over the vehicles.

No PyTorch operator runs on the way (its thread pool, once woken, spins on the cores the kernels' threads
need).

The kernels are compiled with ``torch.utils.cpp_extension`` on first use for this machine's CPU (a C++
compiler and ninja; about a minute, then cached) and release the GIL. Outputs agree with the eager model
to float rounding (tested, ``tests/test_deploy.py``).
"""
from __future__ import annotations

import functools
import hashlib
import platform
import shutil
from pathlib import Path

import numpy as np
import torch

from ..models.common import TAIL_STEPS

SOURCE = Path(__file__).with_name("kernels") / "fused.cpp"
MAX_HIDDEN = 128  # the kernels' limits (kernels/fused.cpp)
MAX_INPUT = 256


def compiler_available() -> tuple[bool, str]:
    """(can this machine build the kernel, why not)."""
    if not any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        return False, "no C++ compiler (c++ / g++ / clang++) to build the fused kernels"
    if shutil.which("ninja") is None:
        try:
            import ninja  # noqa: F401  (pip's ninja puts the binary on the path of its own scripts)
        except ImportError:
            return False, "no ninja (torch.utils.cpp_extension builds with it): pip install ninja"
    return True, ""


@functools.lru_cache(maxsize=1)
def load_kernel():
    """The compiled kernel module. Built for this CPU (-march=native): the build's name carries a hash of
    the source and of the CPU's model and flags, so a cached build is never loaded on another CPU."""
    from torch.utils.cpp_extension import load

    from .common import cpu_flags

    ok, why = compiler_available()
    if not ok:
        raise RuntimeError(why)
    info = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []
    # x86 names its model and flags, ARM its implementer, part and features: the first core's lines
    cpu = list(dict.fromkeys(line.strip() for line in info if line.split(":")[0].strip() in (
        "model name", "flags", "Features", "CPU implementer", "CPU part")))
    key = hashlib.sha1("\n".join([SOURCE.read_text(), platform.machine(), platform.processor(), *cpu,
                                  " ".join(sorted(cpu_flags())), torch.__version__]).encode()).hexdigest()[:12]
    return load(name=f"gstcn_fused_{key}", sources=[str(SOURCE)], verbose=False,
                extra_cflags=["-O3", "-march=native", "-ffast-math", "-fopenmp-simd"])


def supports(model) -> tuple[bool, str]:
    """(can the kernel run ``model``'s vehicle stage, why not)."""
    cfg = getattr(model, "cfg", None)
    if cfg is None or not hasattr(model, "vehicle_stage"):
        return False, "onnx-fused is a GSTCN path (scene and vehicle stages)"
    if not cfg.use_gru:
        return False, "the model has no GRU encoder-decoder (--no-gru)"
    if cfg.hidden > MAX_HIDDEN or cfg.channels > MAX_INPUT:
        return False, f"hidden {cfg.hidden} / channels {cfg.channels} beyond the kernel's {MAX_HIDDEN} / {MAX_INPUT}"
    if not cfg.min_distance > 0:
        return False, f"min_distance {cfg.min_distance}: must be positive"
    if any(act.weight.numel() != 1 for act in model.gcn_act):
        return False, "the kernel's graph convolution takes one PReLU slope per layer"
    return True, ""


def supports_tde(model) -> tuple[bool, str]:
    """(can the TDE kernel run ``model``'s temporal stage, why not)."""
    ok, why = supports(model)
    if not ok:
        return ok, why
    if not model.cfg.use_tde:
        return False, "the model has no TDE (--no-tde): its time map runs in onnxruntime (onnx-fused)"
    if any(act.weight.numel() != 1 for act in model.tde_act):
        return False, "the TDE kernel takes one PReLU slope per layer"
    return True, ""


class _KernelStage:
    """What every kernel stage holds: the model's config, the compiled kernels, ``workers`` threads (a
    shared ``pool``, or one of its own)."""

    def __init__(self, model, workers: int = 1, pool=None):
        ok, why = supports(model)
        if not ok:
            raise ValueError(why)
        self.kernel = load_kernel()
        self.cfg = model.cfg
        self.workers = max(1, int(workers))
        self.pool = pool if pool is not None or self.workers == 1 else _pool(self.workers)


class FusedVehicleStage(_KernelStage):
    """GSTCN's ``vehicle_stage`` (eval mode: dropout is the identity) on the fused kernel, the vehicles
    split across ``workers`` threads."""

    def __init__(self, model, workers: int = 1, pool=None):
        super().__init__(model, workers, pool)
        e, d = model.encoder, model.decoder
        self.weights = (*_gate_padded(e), *_gate_padded(d), model.head.weight.detach().float().t().contiguous(),
                        model.head.bias.detach().float().contiguous())

    def __call__(self, seq: torch.Tensor, tail: torch.Tensor) -> torch.Tensor:
        """Same interface as ``GSTCN.vehicle_stage``: seq [M, F, C], tail [M, TAIL_STEPS, 2] -> [M, F, 5]
        (``to_params`` in the kernel too, each thread on its own vehicles)."""
        seq, tail = seq.float().contiguous(), tail.float().contiguous()
        raw = torch.empty(seq.shape[0], seq.shape[1], 5, dtype=torch.float32)
        out = torch.empty_like(raw)
        cv = self.cfg.output == "cv_residual"

        def run(lo, hi):
            self.kernel.vehicle_stage(seq, *self.weights, raw, lo, hi)
            self.kernel.params_stage(raw, tail, cv, float(self.cfg.pos_scale), out, lo, hi)

        _split(run, len(seq), self.workers, self.pool)
        return out


LANES = 16  # the kernel's vector width in floats (kernels/fused.cpp, kLanes)


def _gate_padded(gru):
    """A torch GRU's weights as the kernel reads them: transposed to [inputs][3 Hp] and biases [3 Hp], each
    gate's H units padded with zeros to Hp, a multiple of the kernel's vector width (torch allocates them
    64-byte aligned)."""
    H = gru.hidden_size
    Hp = -(-H // LANES) * LANES

    def pad(w):  # [3H, ...] -> [3, Hp, ...]
        out = torch.zeros(3, Hp, *w.shape[1:], dtype=torch.float32)
        out[:, :H] = w.detach().float().reshape(3, H, *w.shape[1:])
        return out

    wt = lambda w: pad(w).reshape(3 * Hp, -1).t().contiguous()
    return wt(gru.weight_ih_l0), wt(gru.weight_hh_l0), pad(gru.bias_ih_l0).reshape(-1), pad(gru.bias_hh_l0).reshape(-1)


def _pool(workers: int):
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(workers - 1, thread_name_prefix="gstcn-fused")


def _split(run, n: int, workers: int, pool) -> None:
    """run(lo, hi) on up to ``workers`` slices of range(n) at once (this thread takes the first; no empty
    slice)."""
    cuts = np.linspace(0, n, min(workers, max(1, n)) + 1).round().astype(int)
    pending = [pool.submit(run, int(cuts[k]), int(cuts[k + 1])) for k in range(1, len(cuts) - 1)] if pool else []
    try:
        run(int(cuts[0]), int(cuts[1]))
    finally:  # never return (or raise) while a slice is still writing into the caller's tensor
        for f in pending:
            f.exception()
    for f in pending:
        f.result()


class FusedSpatialStage(_KernelStage):
    """``GSTCN.spatial_stage`` on the kernel: hist [B, N, T, 2], hist_mask, veh_mask -> [B, T, C, N], the
    time steps split across ``workers`` threads."""

    INPUTS = {"displacement": 0, "position": 1, "both": 2}
    ADJACENCY = {"reciprocal": 0, "distance": 1, "ones": 2}

    def __init__(self, model, workers: int = 1, pool=None):
        super().__init__(model, workers, pool)
        cfg = self.cfg
        w = lambda p: p.detach().float().contiguous()
        C, layers = cfg.channels, list(zip(model.gcn, model.gcn_act))
        stack = lambda ps, empty: w(torch.stack(ps)) if ps else torch.zeros(empty, dtype=torch.float32)
        self.weights = (w(model.embed.weight[:, :, 0, 0]), w(model.embed.bias),
                        stack([c.weight[:, :, 0, 0] for c, _ in layers], (0, C, C)),
                        stack([c.bias for c, _ in layers], (0, C)), stack([a.weight[0] for _, a in layers], (0,)))
        self.options = (self.INPUTS[cfg.inputs], bool(cfg.observed_input), float(cfg.pos_scale), bool(cfg.use_gcn),
                        self.ADJACENCY[cfg.adjacency], float(cfg.min_distance))

    def __call__(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        hist = torch.as_tensor(hist, dtype=torch.float32).contiguous()
        hist_mask = torch.as_tensor(hist_mask, dtype=torch.bool).contiguous()
        veh_mask = torch.as_tensor(veh_mask, dtype=torch.bool).contiguous()
        B, N, T, _ = hist.shape
        out = torch.empty(B, T, self.cfg.channels, N, dtype=torch.float32)
        _split(lambda lo, hi: self.kernel.spatial_stage(hist, hist_mask, veh_mask, *self.weights, *self.options, out,
                                                        lo, hi), B * T, self.workers, self.pool)
        return out


class FusedTemporalStage(_KernelStage):
    """``GSTCN.temporal_stage`` (the TDE) on the kernel: x [B, T, C, N], veh_mask [B, N] -> [B*N, F, C]. With
    fewer scenes than ``workers`` the threads share each scene's rows (meeting between layers), otherwise
    each takes whole scenes."""

    def __init__(self, model, workers: int = 1, pool=None):
        super().__init__(model, workers, pool)
        w = lambda t: t.detach().float().contiguous()
        convs = list(model.tde)
        F = self.cfg.fut_steps
        self.weights = (w(convs[0].weight.permute(1, 2, 3, 0)),  # [T][3][3][F]: output channels last
                        w(torch.stack([c.weight.permute(1, 2, 3, 0) for c in convs[1:]])) if len(convs) > 1
                        else torch.zeros(0, F, 3, 3, F),
                        w(torch.stack([c.bias for c in convs])), w(torch.stack([a.weight[0] for a in model.tde_act])))

    def __call__(self, x: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(x, dtype=torch.float32).contiguous()
        veh_mask = torch.as_tensor(veh_mask, dtype=torch.bool).contiguous()
        B, T, C, N = x.shape
        F = self.cfg.fut_steps
        parts = self.workers
        width = -(-N // LANES) * LANES + LANES  # >= the vectors' columns + the two border columns
        scratch = torch.empty(parts if B >= parts else 1, 2, max(T, F), C + 2, width)  # the kernel zeros its border
        out = torch.empty(B * N, F, C, dtype=torch.float32)
        barrier = self.kernel.SpinBarrier(parts)
        run = lambda k: self.kernel.temporal_stage(x, veh_mask, *self.weights, scratch, out, k, parts, barrier)
        _parts(run, parts, self.pool)
        return out


def _parts(run, parts: int, pool, wait: bool = True) -> None:
    """run(k) for k in range(parts) at once (this thread takes 0). Raises the first thread's own error rather
    than the 'another thread failed' of the threads it stopped. ``wait=False``: when run(0) returns, run
    has ended on every thread with its work done (it ends at a barrier), so the others' futures are not
    waited for (a sleeping thread's wake-up on the future cost about 0.2 ms here); on an error they are."""
    pending = [pool.submit(run, k) for k in range(1, parts)] if pool else []
    errors = []
    try:
        run(0)
    except BaseException as e:  # re-raised below, after every thread has stopped
        errors.append(e)
    if wait or errors:
        errors += [e for e in (f.exception() for f in pending) if e is not None]
    if errors:
        raise next((e for e in errors if BROKEN not in str(e)), errors[0])


BROKEN = "another thread of this call failed"  # kernels/fused.cpp, SpinBarrier::wait


class FusedPredictor:
    """The ``fused`` and ``onnx-fused`` paths (module docstring): ``tde="kernel"`` runs the TDE on the
    package's kernel too (no onnxruntime), ``tde="onnx"`` in onnxruntime. Predictor interface: torch
    tensors or numpy arrays in, a torch tensor [B, N, F, 5] out."""

    def __init__(self, model, threads: int | None = None, workers: int | None = None, tde: str = "onnx"):
        from ..spec import spec_of

        if tde not in ("onnx", "kernel"):
            raise ValueError(f"tde {tde!r}: 'onnx' or 'kernel'")
        model = model.eval()
        self.model, self.spec, self.arch = model, spec_of(model), getattr(model, "arch", "gstcn")
        workers = workers or threads or torch.get_num_threads()
        pool = _pool(workers) if workers > 1 else None
        self.spatial = FusedSpatialStage(model, workers, pool)
        self.kernel = self.spatial.kernel
        self.vehicles = FusedVehicleStage(model, workers, pool)
        if tde == "kernel":
            ok, why = supports_tde(model)
            if not ok:
                raise ValueError(why)
            self.temporal = FusedTemporalStage(model, workers, pool)
        else:
            self.temporal = _onnx_temporal_stage(model, threads, self.spec)

    def eval(self):
        return self

    def run_scene(self, hist, hist_mask, veh_mask):
        """The scene stage: -> (vehicle features [B*N, F, C], tail [B*N, TAIL_STEPS, 2])."""
        hist = torch.as_tensor(hist, dtype=torch.float32)
        hist_mask, veh_mask = torch.as_tensor(hist_mask, dtype=torch.bool), torch.as_tensor(veh_mask, dtype=torch.bool)
        if hist.shape[0] == 0 or hist.shape[1] == 0:
            raise ValueError(f"hist {tuple(hist.shape)}: no scenes or no vehicles, nothing to predict")
        return self.temporal(self.spatial(hist, hist_mask, veh_mask), veh_mask), self.tail(hist, hist_mask, veh_mask)

    def tail(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        """``GSTCN.tail`` on the kernel: -> [B*N, TAIL_STEPS, 2]."""
        hist, hist_mask, veh_mask = hist.contiguous(), hist_mask.contiguous(), veh_mask.contiguous()
        B, N = hist.shape[:2]
        out = torch.empty(B * N, TAIL_STEPS, 2, dtype=torch.float32)
        self.kernel.tail_stage(hist, hist_mask, veh_mask, self.model.cfg.base_velocity == "own-or-neighbours",
                               float(self.model.cfg.min_distance), out, 0, B)
        return out

    def run_vehicles(self, features, tail) -> torch.Tensor:
        """The per-vehicle stage (the fused kernel): -> params [B*N, F, 5]."""
        return self.vehicles(features, tail)

    def __call__(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        B, N = np.shape(hist)[:2]
        if isinstance(self.temporal, FusedTemporalStage):
            out = self._kernels_only(hist, hist_mask, veh_mask)
        else:
            out = self.run_vehicles(*self.run_scene(hist, hist_mask, veh_mask))
        return out.reshape(B, N, *out.shape[1:])

    def _kernels_only(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        """The whole forward pass with every stage on the kernels: the threads are handed the call once and
        meet at a spinning barrier between stages (handing each stage to the pool anew cost about 0.1 ms a
        stage here: a sleeping thread's wake-up)."""
        hist = torch.as_tensor(hist, dtype=torch.float32).contiguous()
        hist_mask = torch.as_tensor(hist_mask, dtype=torch.bool).contiguous()
        veh_mask = torch.as_tensor(veh_mask, dtype=torch.bool).contiguous()
        B, N, T, _ = hist.shape
        if B == 0 or N == 0:
            raise ValueError(f"hist {tuple(hist.shape)}: no scenes or no vehicles, nothing to predict")
        cfg, k = self.model.cfg, self.kernel
        F, C, M, parts = cfg.fut_steps, cfg.channels, B * N, self.temporal.workers
        spatial = torch.empty(B, T, C, N, dtype=torch.float32)
        feats = torch.empty(M, F, C, dtype=torch.float32)
        width = -(-N // LANES) * LANES + LANES
        scratch = torch.empty(parts if B >= parts else 1, 2, max(T, F), C + 2, width)
        tail = torch.empty(M, TAIL_STEPS, 2, dtype=torch.float32)
        raw = torch.empty(M, F, 5, dtype=torch.float32)
        out = torch.empty_like(raw)
        barrier = k.SpinBarrier(parts)
        cut = lambda n, i: (n * i // parts, n * (i + 1) // parts)
        own = cfg.base_velocity == "own-or-neighbours"

        def run(i):
            try:
                k.spatial_stage(hist, hist_mask, veh_mask, *self.spatial.weights, *self.spatial.options, spatial,
                                *cut(B * T, i))
                k.tail_stage(hist, hist_mask, veh_mask, own, float(cfg.min_distance), tail, *cut(B, i))
                barrier.wait()
                k.temporal_stage(spatial, veh_mask, *self.temporal.weights, scratch, feats, i, parts, barrier)
                barrier.wait()
                lo, hi = cut(M, i)
                k.vehicle_stage(feats, *self.vehicles.weights, raw, lo, hi)
                k.params_stage(raw, tail, cfg.output == "cv_residual", float(cfg.pos_scale), out, lo, hi)
                barrier.wait()  # every thread's rows are written: this thread may return
            except BaseException:
                barrier.abort()  # the other threads raise at their next wait instead of waiting forever
                raise

        _parts(run, parts, self.temporal.pool, wait=False)
        return out


def _onnx_temporal_stage(model, threads, spec):
    """``GSTCN.temporal_stage`` exported to ONNX and run by onnxruntime: (x, veh_mask) -> [B*N, F, C]."""
    import onnxruntime as ort

    from .common import MethodModule, example_inputs, trace_onnx

    x = example_inputs(12, spec=spec)
    with torch.no_grad():
        feats = model.spatial_stage(*x)
    proto = trace_onnx(MethodModule(model, "temporal_stage"), (feats, x[2]), ["spatial", "veh_mask"],
                       ["vehicle_features"], {"spatial": {0: "scenes", 3: "vehicles"},
                                              "veh_mask": {0: "scenes", 1: "vehicles"},
                                              "vehicle_features": {0: "scene_vehicles"}}, 17)
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    so.add_session_config_entry("session.force_spinning_stop", "1")  # leave the cores to the kernels' threads
    session = ort.InferenceSession(proto.SerializeToString(), so, providers=["CPUExecutionProvider"])
    return lambda x, veh_mask: torch.from_numpy(
        session.run(None, {"spatial": x.numpy(), "veh_mask": veh_mask.numpy()})[0])
