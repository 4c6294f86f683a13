"""``fused``, ``fused-amx``, ``onnx-fused``: GSTCN on the package's small C++ kernels.

Where the time of one forward pass goes in the library paths (``gstcn bench profile``): many small
operators whose call overhead outweighs their arithmetic, and the TDE's 3x3 convolutions, which
onnxruntime runs as im2col + a matrix product only F = 25 rows high (about a third of this CPU's matrix
rate). The per-vehicle stage (GRU encoder, GRU decoder, output layer) is 2 x 25 sequential steps on small
[vehicles x 32] states (onnxruntime's GRU, one thread, about 47 us a step at 120 vehicles; PyTorch's about
as slow); the spatial part of the scene stage (features, embedding, adjacency, graph convolution) is about
25 element-wise operators on [T x N x N] tensors. The kernels (``kernels/fused.cpp``):

  1. ``spatial_stage``: per time step, features, embedding, the adjacency built on the fly and the graph
     convolution (time steps split across the threads);
  2. ``tail_stage``: ``GSTCN.tail``, the means' constant-velocity base;
  3. the TDE (``GSTCN.temporal_stage``): ``temporal_stage``, direct 3x3 convolutions in fp32 vector
     registers (``fused``), ``temporal_stage_winograd``, the same by Winograd F(4,3) along the feature rows,
     half the multiply-adds (``fused-winograd``; F(2,3), a third fewer, as an option), or
     ``temporal_stage_amx`` on the AMX tile unit in
     split bf16 (``fused-amx``;
     hi + lo parts, three products, ~2^-16 per product: within ``REDUCED_TOLERANCE`` of fp32, not equal
     to it); ``onnx-fused`` runs it in onnxruntime instead, to show what the kernel buys;
  4. ``vehicle_stage`` and ``params_stage``: each vehicle's whole recurrence in one loop, four vehicles at a
     time, the state and the weights in cache, then ``to_params`` (vehicles split across the threads);
     ``fused-amx`` runs ``vehicle_stage_amx`` instead: the GRUs' matrix products on the AMX tile unit in
     split bf16 as its TDE, 16 vehicles per tile, two groups of 16 in lockstep.

``fused`` and ``fused-amx`` hand the whole pass to C++ once (``fused_forward`` on the predictor's own
``Team`` of threads, which meet at spinning barriers between stages); ``onnx-fused`` calls each stage
from Python on a thread pool. No PyTorch operator runs on the way (its thread pool, once woken, spins on
the cores the kernels' threads need).

The kernels are compiled with ``torch.utils.cpp_extension`` on first use for this machine's CPU (a C++
compiler and ninja; about a minute, then cached) and release the GIL. Outputs agree with the eager model
to float rounding (fp32 paths) or to the stated tolerance (``fused-amx``), tested in
``tests/test_deploy.py``.
"""
from __future__ import annotations

import functools
import hashlib
import platform
import shutil
import threading
from pathlib import Path

import numpy as np
import torch

from ..models.common import TAIL_STEPS, apply_tilt, has_maneuvers

SOURCE = Path(__file__).with_name("kernels") / "fused.cpp"
MAX_HIDDEN = 128  # the kernels' limits (kernels/fused.cpp)
# -mprefer-vector-width=512 (x86 only): GCC otherwise vectorises the plain loops (adjacency, gates) with
# 256-bit vectors on AVX-512 CPUs (spatial stage 0.42 -> 0.33 ms on one core here)
CFLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd",
          *(["-mprefer-vector-width=512"] if platform.machine().lower() in ("x86_64", "amd64") else [])]
MAX_INPUT = 256
AMX_FLAGS = {"amx_bf16", "amx_tile", "avx512_bf16"}  # what the AMX TDE kernel needs of the CPU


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
                                  " ".join(sorted(cpu_flags())), torch.__version__, *CFLAGS]).encode()).hexdigest()[:12]
    return load(name=f"gstcn_fused_{key}", sources=[str(SOURCE)], verbose=False, extra_cflags=CFLAGS)


def supports(model) -> tuple[bool, str]:
    """(can the kernel run ``model``'s vehicle stage, why not)."""
    cfg = getattr(model, "cfg", None)
    if cfg is None or not hasattr(model, "vehicle_stage"):
        return False, "onnx-fused is a GSTCN path (scene and vehicle stages)"
    if not cfg.use_gru:
        return False, "the model has no GRU encoder-decoder (--no-gru)"
    if has_maneuvers(model):
        return False, "the kernel's decoder has no maneuver classes (--maneuvers)"
    if getattr(cfg, "graph", "undirected") != "undirected":
        return False, f"the kernel's graph convolution is the paper's undirected one, not {cfg.graph!r}"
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
    split across ``workers`` threads; with ``amx`` the GRUs' products on the AMX tile unit in split bf16
    (``vehicle_stage_amx``)."""

    def __init__(self, model, workers: int = 1, pool=None, amx: bool = False):
        super().__init__(model, workers, pool)
        e, d = model.encoder, model.decoder
        pack = _amx_gru if amx else _gate_padded
        self.amx = amx
        self.weights = (*pack(e), *pack(d), model.head.weight.detach().float().t().contiguous(),
                        model.head.bias.detach().float().contiguous())

    def __call__(self, seq: torch.Tensor, tail: torch.Tensor) -> torch.Tensor:
        """Same interface as ``GSTCN.vehicle_stage``: seq [M, F, C], tail [M, TAIL_STEPS, 2] -> [M, F, 5]
        (``to_params`` in the kernel too, each thread on its own vehicles)."""
        seq, tail = seq.float().contiguous(), tail.float().contiguous()
        raw = torch.empty(seq.shape[0], seq.shape[1], 5, dtype=torch.float32)
        out = torch.empty_like(raw)
        cv = self.cfg.output == "cv_residual"

        stage = self.kernel.vehicle_stage_amx if self.amx else self.kernel.vehicle_stage

        def run(lo, hi):
            stage(seq, *self.weights, raw, lo, hi)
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


def _amx_gru(gru):
    """A torch GRU's weights as vehicle_stage_amx reads them: each product's transposed matrix
    (``_gate_padded``: [inputs][3 Hp]) with its inputs padded to a multiple of 32 (the hidden inputs to
    Hp first, as the state is held), cut into [16 input pairs][16 columns][2] bf16 tiles per 32-input
    block and 16-column block, hi and lo ([KB, Jb, 2, 16, 16, 2] as int16); the biases as [Jb, 16, 16] fp32
    tiles, each row one block's biases."""
    wih_t, whh_t, bih, bhh = _gate_padded(gru)

    def tiles(wt):
        K, G = wt.shape
        kb, jb = -(-K // 32), G // 16
        full = torch.zeros(kb * 32, G)
        full[:K] = wt
        t = full.reshape(kb, 16, 2, jb, 16).permute(0, 3, 1, 4, 2)  # [kb][pair][2][jb][col] -> [kb][jb][pair][col][2]
        return _hi_lo(t, 2)

    return tiles(wih_t), tiles(whh_t), _bias_tiles(bih), _bias_tiles(bhh)


def _hi_lo(t: torch.Tensor, dim: int) -> torch.Tensor:
    """``t`` in split bf16, hi = bf16(t) and lo = bf16(t - hi) stacked at ``dim``, as int16 (the kernels' tiles)."""
    hi = t.to(torch.bfloat16)
    return torch.stack([hi, (t - hi.float()).to(torch.bfloat16)], dim).view(torch.int16).contiguous()


def _bias_tiles(b: torch.Tensor) -> torch.Tensor:
    """Biases [..., 16 k] as [..., k, 16, 16] fp32 tiles, each row one 16-column block's biases (the tile
    that starts an accumulator)."""
    return b.reshape(*b.shape[:-1], -1, 1, 16).expand(*b.shape[:-1], -1, 16, 16).contiguous()


def _pool(workers: int):
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(workers - 1, thread_name_prefix="gstcn-fused")


def _split(run, n: int, workers: int, pool) -> None:
    """run(lo, hi) on up to ``workers`` slices of range(n) at once (this thread takes the first; no empty
    slice; returns or raises only when every slice has stopped writing into the caller's tensor)."""
    cuts = np.linspace(0, n, min(workers, max(1, n)) + 1).round().astype(int)
    _parts(lambda k: run(int(cuts[k]), int(cuts[k + 1])), len(cuts) - 1, pool)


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


def _padded_width(N: int) -> int:
    """Columns of a TDE kernel's padded plane for N vehicles: the vector (or tile) columns + the borders."""
    return -(-N // LANES) * LANES + LANES


class FusedTemporalStage(_KernelStage):
    """``GSTCN.temporal_stage`` (the TDE) on the fp32 kernel: x [B, T, C, N], veh_mask [B, N] -> [B*N, F, C].
    With fewer scenes than ``workers`` the threads share each scene's rows (meeting between layers),
    otherwise each takes whole scenes. ``scratch`` and ``launch`` are what ``FusedPredictor`` calls on each
    thread of a whole forward pass; ``weights`` is what ``launch`` passes to the kernel."""

    def __init__(self, model, workers: int = 1, pool=None):
        super().__init__(model, workers, pool)
        self._calls = threading.Lock()
        self.weights = self._pack(model)

    def _pack(self, model) -> tuple:
        w = lambda t: t.detach().float().contiguous()
        convs, F = list(model.tde), self.cfg.fut_steps
        return (w(convs[0].weight.permute(1, 2, 3, 0)),  # [T][3][3][F]: output channels last
                w(torch.stack([c.weight.permute(1, 2, 3, 0) for c in convs[1:]])) if len(convs) > 1
                else torch.zeros(0, F, 3, 3, F),
                w(torch.stack([c.bias for c in convs])), _slopes(model))

    def scratch(self, B: int, N: int) -> tuple:
        """Uninitialised work buffers for one call (the kernel zeros the borders it reads)."""
        S = self.workers if B >= self.workers else 1
        T, F, C = self.cfg.hist_steps, self.cfg.fut_steps, self.cfg.channels
        return (torch.empty(S, 2, max(T, F), C + 2, _padded_width(N)),)

    def launch(self, x, veh_mask, scratch, out, part, barrier) -> None:
        self.kernel.temporal_stage(x, veh_mask, *self.weights, *scratch, out, part, self.workers, barrier)

    def __call__(self, x: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(x, dtype=torch.float32).contiguous()
        veh_mask = torch.as_tensor(veh_mask, dtype=torch.bool).contiguous()
        B, T, C, N = x.shape
        if T != self.cfg.hist_steps or C != self.cfg.channels:
            raise ValueError(f"x [B, T, C, N] = {tuple(x.shape)}: the model takes T = {self.cfg.hist_steps}, "
                             f"C = {self.cfg.channels}")
        out = torch.empty(B * N, self.cfg.fut_steps, C, dtype=torch.float32)
        scratch, barrier = self.scratch(B, N), self.kernel.SpinBarrier(self.workers)
        # one call at a time: the parts meet at a barrier on a shared pool, and two calls' parts queued
        # across each other would each hold a pool thread spinning for a part that never starts
        with self._calls:
            _parts(lambda k: self.launch(x, veh_mask, scratch, out, k, barrier), self.workers, self.pool)
        return out


# Winograd F(m,3)'s G (kernels/fused.cpp, WinoTile, holds B^T and A^T): m + 2 rows, one per transformed row
WINOGRAD_G = {2: [[1, 0, 0], [1 / 2, 1 / 2, 1 / 2], [1 / 2, -1 / 2, 1 / 2], [0, 0, 1]],
              4: [[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6], [1 / 24, 1 / 12, 1 / 6],
                  [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]]}
WINOGRAD_TILE = 4  # F(4,3): half the direct form's multiply-adds (F(2,3): a third fewer; README, Performance)


class WinogradTemporalStage(FusedTemporalStage):
    """The TDE by Winograd F(m,3) along the feature rows, fp32 (kernels/fused.cpp, temporal_stage_winograd):
    ``tile`` m = 2 (a third fewer multiply-adds than the direct form) or 4 (half); same interface and threads
    as ``FusedTemporalStage``."""

    def __init__(self, model, workers: int = 1, pool=None, tile: int = WINOGRAD_TILE):
        if tile not in WINOGRAD_G:
            raise ValueError(f"Winograd tile {tile}: 2 or 4 output rows")
        self.tile = tile
        super().__init__(model, workers, pool)

    def _pack(self, model) -> tuple:
        w0, w, bias, prelu = super()._pack(model)
        return w0, w, winograd_rows(w0, 1, self.tile), winograd_rows(w, 2, self.tile), bias, prelu

    def scratch(self, B: int, N: int) -> tuple:
        T, F = self.cfg.hist_steps, self.cfg.fut_steps
        return (*super().scratch(B, N), torch.empty(self.workers, self.tile + 2, max(T, F), _padded_width(N)))

    def launch(self, x, veh_mask, scratch, out, part, barrier) -> None:
        self.kernel.temporal_stage_winograd(x, veh_mask, *self.weights, *scratch, out, part, self.workers, barrier)


def winograd_rows(w: torch.Tensor, dim: int, tile: int = WINOGRAD_TILE) -> torch.Tensor:
    """3x3 kernels with the 3 row taps at ``dim`` (the input channels at ``dim`` - 1, then the column taps and
    the output channels) -> G w with its m + 2 rows moved in front of the input channels: [Cin][3][3][F] ->
    [m + 2][Cin][3][F]. Computed in float64, rounded once to float32."""
    G = torch.tensor(WINOGRAD_G[tile], dtype=torch.float64)
    g = torch.tensordot(w.double(), G, dims=([dim], [1]))  # the transformed axis last
    return g.movedim(-1, dim - 1).float().contiguous()


class AmxTemporalStage(FusedTemporalStage):
    """The TDE on the AMX tile unit in split bf16 (kernels/fused.cpp, temporal_stage_amx): same interface
    and threads as ``FusedTemporalStage``."""

    def _pack(self, model) -> tuple:
        ok, why = supports_amx(model)
        if not ok:
            raise ValueError(why)
        return (*_amx_weights(model), _slopes(model))

    def scratch(self, B: int, N: int) -> tuple:
        C, S, wn = self.cfg.channels, self.workers if B >= self.workers else 1, _padded_width(N)
        return (torch.empty(S, 2, 2, C + 2, wn, 32, dtype=torch.int16),
                torch.empty(S, 2, C + 2, wn, 32, dtype=torch.float32))

    def launch(self, x, veh_mask, scratch, out, part, barrier) -> None:
        self.kernel.temporal_stage_amx(x, veh_mask, *self.weights, self.cfg.fut_steps, *scratch, out, part,
                                       self.workers, barrier)


def _slopes(model) -> torch.Tensor:
    """The TDE's PReLU slopes [L] (one per layer: supports_tde)."""
    return torch.stack([a.weight[0] for a in model.tde_act]).detach().float().contiguous()


def supports_amx(model) -> tuple[bool, str]:
    """(can the AMX TDE kernel run ``model``, why not)."""
    from .common import cpu_flags

    ok, why = supports_tde(model)
    if not ok:
        return ok, why
    if not AMX_FLAGS <= cpu_flags():
        return False, f"the CPU has no AMX bf16 tile unit ({', '.join(sorted(AMX_FLAGS))})"
    if model.cfg.hist_steps > 32 or model.cfg.fut_steps > 32:
        return False, "the AMX TDE kernel takes at most 32 history and 32 future steps"
    if not load_kernel().amx_available():
        return False, "this build or the operating system gives no AMX tile state to this process"
    return True, ""


def _amx_weights(model):
    """The TDE's weights as the AMX kernel reads them: per layer, tap (dc, dn), block of 16 output channels
    and hi / lo, a [16 input-channel pairs][16 outputs][2] bf16 tile (stored as int16), the channels padded
    to 32 with zeros; and the biases as [16 x 16] fp32 tiles, each row one block's biases."""
    convs = list(model.tde)
    L = len(convs)
    full = torch.zeros(L, 32, 32, 9)
    bias = torch.zeros(L, 32)
    for i, conv in enumerate(convs):
        w = conv.weight.detach().float()  # [F, Cin, 3, 3]
        F, cin = w.shape[:2]
        full[i, :F, :cin] = w.reshape(F, cin, 9)
        bias[i, :F] = conv.bias.detach().float()
    t = full.reshape(L, 2, 16, 16, 2, 9).permute(0, 5, 1, 3, 2, 4)  # [co][ci][tap] -> [tap][block][pair][co][2]
    return _hi_lo(t, 3), _bias_tiles(bias)


def _parts(run, parts: int, pool) -> None:
    """run(k) for k in range(parts) at once (this thread takes 0). Raises the first thread's own error rather
    than the 'another thread failed' of the threads it stopped."""
    pending = [pool.submit(run, k) for k in range(1, parts)] if pool else []
    errors = []
    try:
        run(0)
    except BaseException as e:  # re-raised below, after every thread has stopped
        errors.append(e)
    errors += [e for e in (f.exception() for f in pending) if e is not None]
    if errors:
        raise next((e for e in errors if BROKEN not in str(e)), errors[0])


TDE_KINDS = {"kernel": 0, "amx": 1, "winograd": 2}  # fused_forward's `tde` (kernels/fused.cpp)
BROKEN = "another thread of this call failed"  # kernels/fused.cpp, SpinBarrier::wait
NO_STAMPS = torch.empty(0, dtype=torch.float64)
SPIN_MS = 1.0  # how long the fused path's threads stay awake after a call (kernels/fused.cpp, Team)


class FusedPredictor:
    """The ``fused``, ``fused-amx``, ``fused-winograd`` and ``onnx-fused`` paths (module docstring):
    ``tde="kernel"`` runs the TDE on the package's fp32 kernel too (no onnxruntime), ``tde="amx"`` on the AMX
    kernel (split bf16), ``tde="winograd"`` on the fp32 Winograd kernel (F(m,3), m = ``winograd_tile``),
    ``tde="onnx"`` in onnxruntime. Predictor interface: torch tensors or numpy arrays in, a torch tensor
    [B, N, F, 5] out."""

    def __init__(self, model, threads: int | None = None, workers: int | None = None, tde: str = "onnx",
                 winograd_tile: int = WINOGRAD_TILE):
        from ..spec import spec_of

        if tde not in TDE_KINDS and tde != "onnx":
            raise ValueError(f"tde {tde!r}: 'onnx', 'kernel', 'amx' or 'winograd'")
        model = model.eval()
        self.model, self.spec, self.arch = model, spec_of(model), getattr(model, "arch", "gstcn")
        self.jitter_tilt = getattr(model, "jitter_tilt", None)  # applied to the kernels' output (apply_tilt)
        workers = workers or threads or torch.get_num_threads()
        pool = _pool(workers) if workers > 1 else None
        self.spatial = FusedSpatialStage(model, workers, pool)
        self.kernel = self.spatial.kernel
        self.vehicles = FusedVehicleStage(model, workers, pool, amx=tde == "amx")
        if tde in TDE_KINDS:
            ok, why = (supports_amx if tde == "amx" else supports_tde)(model)
            if not ok:
                raise ValueError(why)
            stage = {"kernel": FusedTemporalStage, "amx": AmxTemporalStage, "winograd": WinogradTemporalStage}[tde]
            self.temporal = (stage(model, workers, pool, tile=winograd_tile) if tde == "winograd"
                             else stage(model, workers, pool))
            self.team = self.kernel.Team(workers, SPIN_MS)
            cfg = model.cfg
            # fused_forward's arguments between the scene tensors and the buffers
            self._args = (list(self.spatial.weights), *self.spatial.options, cfg.base_velocity == "own-or-neighbours",
                          TDE_KINDS[tde], list(self.temporal.weights), cfg.fut_steps,
                          list(self.vehicles.weights), cfg.output == "cv_residual")
            self._buffers, self._buffers_lock = {}, threading.Lock()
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
        return apply_tilt(self, out.reshape(B, N, *out.shape[1:]), hist, hist_mask)

    def stage_times(self, hist, hist_mask, veh_mask) -> tuple[float, float]:
        """(scene stage ms, vehicle stage ms) of one whole pass, timed inside it (``fused`` and ``fused-amx``):
        from the first part's start to the TDE's last barrier, and from there to the last part's end."""
        stamps = torch.empty(self.temporal.workers, 4, dtype=torch.float64)
        self._kernels_only(hist, hist_mask, veh_mask, stamps=stamps)
        s = stamps.numpy()
        return (s[:, 2].max() - s[:, 0].min()) / 1e3, (s[:, 3].max() - s[:, 2].max()) / 1e3

    def _kernels_only(self, hist, hist_mask, veh_mask, fail_part: int = -1, stamps=None) -> torch.Tensor:
        """The whole forward pass with every stage on the kernels, in one call into C++ on the predictor's
        own threads (``kernels/fused.cpp``, Team and fused_forward). ``fail_part`` is for the tests,
        ``stamps`` for ``stage_times``."""
        hist = torch.as_tensor(hist, dtype=torch.float32).contiguous()
        hist_mask = torch.as_tensor(hist_mask, dtype=torch.bool).contiguous()
        veh_mask = torch.as_tensor(veh_mask, dtype=torch.bool).contiguous()
        B, N, T, _ = hist.shape
        if B == 0 or N == 0:
            raise ValueError(f"hist {tuple(hist.shape)}: no scenes or no vehicles, nothing to predict")
        cfg = self.model.cfg
        if T != cfg.hist_steps:  # the AMX kernel's padded weights would take any T <= 32 silently
            raise ValueError(f"hist has {T} history points, the model takes {cfg.hist_steps}")
        out = torch.empty(B * N, cfg.fut_steps, 5, dtype=torch.float32)
        # the work buffers (3.5 MB at 120 vehicles) are kept for the next call of the same shape: allocated
        # afresh, they were mapped and unmapped at every call, which cost 0.4-1 ms here (page faults, and
        # the other core interrupted to flush its address translations); a call that finds them in use
        # (another thread's) allocates its own
        own = self._buffers_lock.acquire(blocking=False)
        try:
            bufs = self._buffers.get((B, N, T)) if own else None
            if bufs is None:
                bufs = self._work_buffers(B, N, T)
                if own:
                    self._buffers = {(B, N, T): bufs}
            self.kernel.fused_forward(self.team, hist, hist_mask, veh_mask, *self._args, [*bufs[:4], out, *bufs[4:]],
                                      fail_part, NO_STAMPS if stamps is None else stamps)
        finally:
            if own:
                self._buffers_lock.release()
        return out

    def _work_buffers(self, B: int, N: int, T: int) -> list:
        """spatial stage out, vehicle features, tail, raw output layer, the TDE's scratch."""
        cfg = self.model.cfg
        F, C, M = cfg.fut_steps, cfg.channels, B * N
        return [torch.empty(B, T, C, N), torch.empty(M, F, C), torch.empty(M, TAIL_STEPS, 2), torch.empty(M, F, 5),
                *self.temporal.scratch(B, N)]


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
