"""Optimised and exported inference paths, each a drop-in predictor with GSTCN's interface.

  eager        the vectorised PyTorch model (``GSTCN.forward``)
  torchscript  ``torch.jit.trace`` of it (saved with ``torch.jit.save``; loads without this package)
  compile      ``torch.compile`` (inductor; needs a C++ compiler; compiles per input shape)
  onnx         ONNX file (opset 17, dynamic batch and vehicle axes) run by onnxruntime

Every path is checked against eager with :func:`max_mean_difference` (tests and ``gstcn export --check``):
the means agree to ``MEAN_TOLERANCE`` metres.
"""
from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

BACKENDS = ("eager", "torchscript", "compile", "onnx")
MEAN_TOLERANCE = 1e-4  # m, largest |mu_path - mu_eager| over all vehicles and steps (float32 paths)
INPUT_NAMES = ["hist", "hist_mask", "veh_mask"]


def example_inputs(n_vehicles: int = 12, batch: int = 1, hist_steps: int = 16, seed: int = 0):
    """A plausible freeway scene batch: vehicles on 6 lanes within +-100 m, 10-30 m/s, 5 Hz history,
    relative to the first vehicle at t0 (as batches from ``collate_scenes`` are)."""
    g = np.random.default_rng(seed)
    lane = g.integers(0, 6, (batch, n_vehicles))
    lon0 = g.uniform(-100, 100, (batch, n_vehicles))
    v = g.uniform(10, 30, (batch, n_vehicles))
    t = np.arange(-(hist_steps - 1), 1) * 0.2
    lon = lon0[..., None] + v[..., None] * t + g.normal(0, 0.05, (batch, n_vehicles, hist_steps))
    lat = (lane[..., None] + 0.5) * 3.66 + g.normal(0, 0.1, (batch, n_vehicles, hist_steps))
    hist = np.stack([lon, lat], -1)
    hist -= hist[:, :1, -1:, :]
    hm = np.ones((batch, n_vehicles, hist_steps), bool)
    vm = np.ones((batch, n_vehicles), bool)
    return torch.from_numpy(hist.astype(np.float32)), torch.from_numpy(hm), torch.from_numpy(vm)


def export_onnx(model, path: str | Path, opset: int = 17) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dyn = {"hist": {0: "scenes", 1: "vehicles"}, "hist_mask": {0: "scenes", 1: "vehicles"},
           "veh_mask": {0: "scenes", 1: "vehicles"}, "params": {0: "scenes", 1: "vehicles"}}
    tmp = path.with_name(f".{path.name}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.eval(), example_inputs(12), str(tmp), input_names=INPUT_NAMES,
                          output_names=["params"], dynamic_axes=dyn, opset_version=opset, dynamo=False)
    tmp.replace(path)  # atomic: a half-written model file never sits under the final name
    return path


class OnnxPredictor:
    """onnxruntime session with the predictor interface: takes torch tensors or numpy arrays, returns a
    torch tensor [B, N, F, 5]."""

    def __init__(self, path: str | Path, threads: int | None = None):
        import onnxruntime as ort

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such ONNX model")
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.path = path

    def eval(self):
        return self

    def __call__(self, hist, hist_mask, veh_mask) -> torch.Tensor:
        feed = {"hist": np.asarray(hist, dtype=np.float32), "hist_mask": np.asarray(hist_mask, dtype=bool),
                "veh_mask": np.asarray(veh_mask, dtype=bool)}
        return torch.from_numpy(self.session.run(None, feed)[0])


def export_torchscript(model, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    traced = trace(model)
    tmp = path.with_name(f".{path.name}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is deprecated but still the
        torch.jit.save(traced, str(tmp))                      # format C++ stacks load without Python
    tmp.replace(path)
    return path


def trace(model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # traced on one shape; shapes are read at run time (no Python branches depend on them), and
        # check_inputs verifies a second shape traces to the same graph
        return torch.jit.trace(model.eval(), example_inputs(12, 2), check_inputs=[example_inputs(31, 1, seed=1)])


def optimize(model, backend: str = "eager", onnx_path: str | Path | None = None, threads: int | None = None):
    """A predictor for ``backend`` built from a trained (eval-mode) model."""
    model = model.eval()
    if backend == "eager":
        return model
    if backend == "torchscript":
        return trace(model)
    if backend == "compile":
        return torch.compile(model, dynamic=False)
    if backend == "onnx":
        if onnx_path is None:
            onnx_path = Path(tempfile.mkdtemp(prefix="gstcn-onnx-")) / "model.onnx"
        return OnnxPredictor(export_onnx(model, onnx_path), threads)
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")


@torch.no_grad()
def max_mean_difference(reference, other, sizes=(1, 12, 60, 120), batch: int = 2, seed: int = 0) -> float:
    """Largest |mu_other - mu_reference| (m) over scenes of the given sizes."""
    worst = 0.0
    for k, n in enumerate(sizes):
        x = example_inputs(n, batch, seed=seed + k)
        a = reference(*x)[..., :2]
        b = other(*x)[..., :2]
        worst = max(worst, float((a.double() - b.double()).abs().max()))
    return worst


def load_torchscript(path: str | Path):
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such TorchScript file")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(str(path)).eval()
