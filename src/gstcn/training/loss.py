"""Bivariate Gaussian negative log-likelihood over valid (masked) vehicle-steps."""
from __future__ import annotations

import math

import torch

LOG_2PI = math.log(2 * math.pi)


def bivariate_nll(params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-point NLL. params [..., 5] = mu_x, mu_y, sigma_x, sigma_y, rho; target [..., 2].

    -log N = log(2 pi) + log sx + log sy + 0.5 log(1 - rho^2) + z / (2 (1 - rho^2)),
    z = (dx/sx)^2 + (dy/sy)^2 - 2 rho (dx/sx)(dy/sy). Computed in float64-safe form: sigmas and
    1 - rho^2 are clamped away from 0 so the loss is finite for any network output."""
    mx, my, sx, sy, rho = params.unbind(-1)
    sx = sx.clamp(min=1e-4)
    sy = sy.clamp(min=1e-4)
    one_m = (1 - rho * rho).clamp(min=1e-6)
    nx = (target[..., 0] - mx) / sx
    ny = (target[..., 1] - my) / sy
    z = nx * nx + ny * ny - 2 * rho * nx * ny
    return LOG_2PI + torch.log(sx) + torch.log(sy) + 0.5 * torch.log(one_m) + z / (2 * one_m)


def masked_nll(params: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean NLL over the points where ``mask`` is true (the paper sums; the mean only rescales the
    learning rate and keeps batches with different numbers of vehicles comparable)."""
    nll = bivariate_nll(params, target)
    m = mask.to(nll.dtype)
    return (nll * m).sum() / m.sum().clamp(min=1.0)


def training_loss(model, batch: dict) -> torch.Tensor:
    """The loss a model is trained with on a batch from ``collate_scenes``: its own ``training_loss`` where
    it has one (CS-LSTM-M: NLL under the true maneuvers + their cross-entropy), the masked NLL otherwise."""
    if hasattr(model, "training_loss"):
        return model.training_loss(batch)
    return masked_nll(model(batch["hist"], batch["hist_mask"], batch["veh_mask"]), batch["fut"], batch["fut_mask"])
