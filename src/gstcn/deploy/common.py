"""What the inference paths share (``export`` and ``fused`` both read it): example scenes, ONNX tracing, the
CPU's feature flags."""
from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from ..spec import DEFAULT_SPEC, LANE_WIDTH, SceneSpec


def example_inputs(n_vehicles: int = 12, batch: int = 1, spec: SceneSpec = DEFAULT_SPEC, seed: int = 0,
                   points: int | None = None):
    """A plausible freeway scene batch for ``spec``: vehicles on 6 lanes within +- the spec's range,
    10-30 m/s, relative to the first vehicle at t0 (as batches from ``collate_scenes`` are). ``points``
    (default: the spec's history) ending at t0 = the last one; hist [B, N, points, 2] and masks."""
    hist_steps = spec.hist_steps if points is None else points
    g = np.random.default_rng(seed)
    lane = g.integers(0, 6, (batch, n_vehicles))
    lon0 = g.uniform(-spec.lon_range, spec.lon_range, (batch, n_vehicles))
    v = g.uniform(10, 30, (batch, n_vehicles))
    t = np.arange(-(hist_steps - 1), 1) * spec.dt
    lon = lon0[..., None] + v[..., None] * t + g.normal(0, 0.05, (batch, n_vehicles, hist_steps))
    lat = (lane[..., None] + 0.5) * LANE_WIDTH + g.normal(0, 0.1, (batch, n_vehicles, hist_steps))
    hist = np.stack([lon, lat], -1)
    hist -= hist[:, :1, -1:, :]
    hm = np.ones((batch, n_vehicles, hist_steps), bool)
    vm = np.ones((batch, n_vehicles), bool)
    return torch.from_numpy(hist.astype(np.float32)), torch.from_numpy(hm), torch.from_numpy(vm)


def trace_onnx(module, inputs, input_names, output_names, dynamic_axes, opset):
    import onnx

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = Path(tmp) / "m.onnx"
        torch.onnx.export(module.eval(), inputs, str(f), input_names=input_names, output_names=output_names,
                          dynamic_axes=dynamic_axes, opset_version=opset, dynamo=False)
        return onnx.load(str(f))


def cpu_flags() -> set[str]:
    """The CPU's feature flags (Linux /proc/cpuinfo; empty elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


class MethodModule(torch.nn.Module):
    """One method of a model as a module's forward, for tracing a stage on its own (``GSTCN.vehicle_stage``,
    ``GSTCN.temporal_stage``)."""

    def __init__(self, model, method: str):
        super().__init__()
        self.model, self.method = model, method

    def forward(self, *args):
        return getattr(self.model, self.method)(*args)


def carry_dof(predictor, dof):
    """Give ``predictor`` (a deployed path: fused, traced, onnxruntime, compiled) the Student-t degrees of
    freedom per step of the model it was made from (``gaussian.dof_of``; ``dof`` a tensor, a list or None),
    as a fixed ``dof()``: the forward pass gives the t's mean and covariance, the shape of its tails is not
    an output, and without it NLL, ellipses and samples of the deployed path would silently be the
    Gaussian's."""
    from ..gaussian import dof_of

    # a predictor that reads its model's own dof already (torch.compile's wrapper forwards attributes, and
    # setting one would freeze the model's learned dof) is left as it is
    if dof is not None and dof_of(predictor) is None:
        values = torch.as_tensor(dof, dtype=torch.float64).detach().cpu().clone()
        predictor.dof = lambda: values
    return predictor
