"""Pieces every learned predictor shares, so that GSTCN and the baselines differ only in their encoders.

All predictors take hist [B, N, T, 2] (metres, relative to the scene origin), hist_mask [B, N, T] and
veh_mask [B, N] and return [B, N, F, 5] = mu_x, mu_y (metres, same frame), sigma_x, sigma_y (m), rho.
"""
from __future__ import annotations

from dataclasses import field

import torch

from ..spec import DEFAULT_SPEC


def option(default, help: str, choices=None, flag: str | None = None):
    """A model-config field that is also a command-line flag (``models/registry.py`` generates the flags
    from these, so a default is written once). ``flag`` renames the flag (``use_gcn`` -> ``--gcn/--no-gcn``)."""
    return field(default=default, metadata={"help": help, "choices": choices, "flag": flag})


def spec_field(name: str):
    """A config field that comes from the data's scene spec (set by training, never a flag)."""
    return field(default=getattr(DEFAULT_SPEC, name), metadata={"spec": name})


def displacements(hist: torch.Tensor) -> torch.Tensor:
    """Per-step displacement (metres per history step); 0 at the first point and wherever history was back-filled."""
    # slicing rather than torch.diff: same values, and it exports to ONNX
    return hist - torch.cat([hist[:, :, :1], hist[:, :, :-1]], dim=2)


def to_params(out: torch.Tensor, hist: torch.Tensor, output: str = "cv_residual", pos_scale: float = 10.0):
    """Raw network outputs [B, N, F, 5] -> bivariate Gaussian parameters.

    Means are offsets (in units of ``pos_scale`` m) from each vehicle's last position (``output='offset'``)
    or from a constant-velocity extrapolation of its last 0.4 s (``'cv_residual'``); sigma = exp(.) clamped,
    rho = 0.999 tanh(.)."""
    F = out.shape[2]
    mu = hist[:, :, -1:, :] + out[..., :2] * pos_scale
    if output == "cv_residual":
        # velocity from the last 0.4 s (0 for a vehicle seen only at t0: its history is back-filled)
        v = (hist[:, :, -1:, :] - hist[:, :, -3:-2, :]) / 2.0
        steps = torch.arange(1, F + 1, dtype=hist.dtype, device=hist.device).view(1, 1, -1, 1)
        mu = mu + v * steps
    elif output != "offset":
        raise ValueError(f"unknown output {output!r}; use 'cv_residual' or 'offset'")
    sigma = torch.exp(out[..., 2:4].clamp(-6.0, 6.0))
    rho = torch.tanh(out[..., 4:5]) * 0.999
    return torch.cat([mu, sigma, rho], dim=-1)
