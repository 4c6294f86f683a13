"""``onnx-fused``: onnxruntime runs GSTCN's scene stage, the package's fused GRU kernel its per-vehicle stage.

The per-vehicle stage (GRU encoder, GRU decoder, output layer) is 2 x 25 sequential steps on small
[vehicles x 32] states: library GRUs spend most of it in per-step call overhead (onnxruntime's kernel, one
thread, about 47 us a step at 120 vehicles; PyTorch's about as slow). ``kernels/fused_gru.cpp`` runs
each vehicle's whole recurrence in one loop with its state and the weights in cache. It is compiled with
``torch.utils.cpp_extension`` on first use for this machine's CPU (needs a C++ compiler and ninja; about
a minute, then cached), and split over vehicles on ``workers`` threads (the kernel releases the GIL).
Outputs agree with the eager model to float rounding (tested, ``tests/test_deploy.py``).
"""
from __future__ import annotations

import functools
import hashlib
import platform
import shutil
from pathlib import Path

import numpy as np
import torch

from ..models.common import to_params

SOURCE = Path(__file__).with_name("kernels") / "fused_gru.cpp"
MAX_HIDDEN = 128  # the kernel's limits (kernels/fused_gru.cpp)
MAX_INPUT = 256


def compiler_available() -> tuple[bool, str]:
    """(can this machine build the kernel, why not)."""
    if not any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        return False, "no C++ compiler (c++ / g++ / clang++) to build the fused GRU kernel"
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

    from .export import cpu_flags

    ok, why = compiler_available()
    if not ok:
        raise RuntimeError(why)
    cpu = [line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name")][:1] \
        if Path("/proc/cpuinfo").exists() else [platform.processor()]
    key = hashlib.sha1("\n".join([SOURCE.read_text(), *cpu, " ".join(sorted(cpu_flags())),
                                  torch.__version__]).encode()).hexdigest()[:12]
    return load(name=f"gstcn_fused_gru_{key}", sources=[str(SOURCE)], verbose=False,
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
    return True, ""


class FusedVehicleStage:
    """GSTCN's ``vehicle_stage`` (eval mode: dropout is the identity) on the fused kernel, the vehicles
    split across ``workers`` threads."""

    def __init__(self, model, workers: int = 1):
        ok, why = supports(model)
        if not ok:
            raise ValueError(why)
        self.kernel = load_kernel()
        self.cfg = model.cfg
        t = lambda p: p.detach().float().t().contiguous()  # [out, in] -> [in, out]
        v = lambda p: p.detach().float().contiguous()
        e, d = model.encoder, model.decoder
        self.weights = (t(e.weight_ih_l0), t(e.weight_hh_l0), v(e.bias_ih_l0), v(e.bias_hh_l0),
                        t(d.weight_ih_l0), t(d.weight_hh_l0), v(d.bias_ih_l0), v(d.bias_hh_l0),
                        t(model.head.weight), v(model.head.bias))
        self.workers = max(1, int(workers))
        self.pool = None
        if self.workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(self.workers - 1, thread_name_prefix="gstcn-fused")

    def raw(self, seq: torch.Tensor) -> torch.Tensor:
        """seq [M, F, C] -> the output layer's raw values [M, F, 5]."""
        seq = seq.float().contiguous()
        out = torch.empty(seq.shape[0], seq.shape[1], self.weights[-1].shape[0])
        cuts = np.linspace(0, len(seq), min(self.workers, max(1, len(seq))) + 1).round().astype(int)
        run = lambda k: self.kernel.vehicle_stage(seq, *self.weights, out, int(cuts[k]), int(cuts[k + 1]))
        pending = [self.pool.submit(run, k) for k in range(1, len(cuts) - 1)] if self.pool else []
        run(0)  # this thread takes the first slice
        for f in pending:
            f.result()
        return out

    def __call__(self, seq: torch.Tensor, tail: torch.Tensor) -> torch.Tensor:
        """Same interface as ``GSTCN.vehicle_stage``: seq [M, F, C], tail [M, TAIL_STEPS, 2] -> [M, F, 5]."""
        return to_params(self.raw(seq).unsqueeze(0), tail.float().unsqueeze(0), self.cfg.output,
                         self.cfg.pos_scale)[0]


class FusedPredictor:
    """The ``onnx-fused`` path: the exported file's scene stage in onnxruntime (``threads`` intra-op
    threads), then :class:`FusedVehicleStage` on ``workers`` threads. Predictor interface: torch tensors or
    numpy arrays in, a torch tensor [B, N, F, 5] out."""

    def __init__(self, model, onnx_path: str | Path, threads: int | None = None, workers: int | None = None):
        from .export import OnnxPredictor

        workers = workers or threads or torch.get_num_threads()
        self.vehicles = FusedVehicleStage(model.eval(), workers)
        self.onnx = OnnxPredictor(onnx_path, threads, workers=2, vehicle_stage=False)
        self.spec, self.arch = self.onnx.spec, self.onnx.arch

    def eval(self):
        return self

    def run_scene(self, hist, hist_mask, veh_mask):
        """The scene stage (onnxruntime): -> (vehicle features [B*N, F, C], tail [B*N, TAIL_STEPS, 2])."""
        feats, tail = self.onnx.run_scene(hist, hist_mask, veh_mask)
        return torch.from_numpy(feats), torch.from_numpy(tail)

    def run_vehicles(self, features, tail) -> torch.Tensor:
        """The per-vehicle stage (the fused kernel): -> params [B*N, F, 5]."""
        return self.vehicles(features, tail)

    def __call__(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        B, N = np.shape(hist)[:2]
        out = self.run_vehicles(*self.run_scene(hist, hist_mask, veh_mask))
        return out.reshape(B, N, *out.shape[1:])
