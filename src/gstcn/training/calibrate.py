"""Post-hoc calibration of the predicted spreads: one factor per future step on the sigmas.

A model trained by NLL on one site can come out over- or underconfident on others (its 68% ellipse holding
80% of the true positions, say). ``fit_sigma_scale`` looks, on held-out scenes (the validation split), at the
squared Mahalanobis distances d2 of the true positions from the predicted Gaussians at every future step;
scaling both sigmas by c divides d2 by c^2, so the coverage of every ellipse is a function of c alone. Per
step, c is the value on a fine grid that brings the 68% and 95% ellipses' coverage closest to nominal (the
larger of the two misses is minimised): the shape of the error distribution (heavier tails than a Gaussian)
is not changed, only its scale. The factors are written into the checkpoint's ``sigma_scale`` buffer
(``models/common.register_sigma_scale``), so evaluation, predict, export and the online predictor all use
them; the means are unchanged.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .. import gaussian
from ..data.batching import scene_loader
from ..models.checkpoint import STATE_PREFIX, load_model

LEVELS = (0.68, 0.95)
GRID = np.exp(np.linspace(np.log(0.2), np.log(5.0), 801))  # candidate factors, 0.4% apart


@torch.no_grad()
def mahalanobis_by_step(model, ds, indices, batch_size: int = 128) -> list[np.ndarray]:
    """Per future step, the squared Mahalanobis distances of all valid true positions (uncalibrated model)."""
    model.eval()
    saved = model.sigma_scale.clone()
    model.sigma_scale.fill_(1.0)
    F = model.sigma_scale.numel()
    out: list[list[np.ndarray]] = [[] for _ in range(F)]
    try:
        for b in scene_loader(ds, indices, batch_size):
            p = model(*b.inputs).double()
            d2 = gaussian.mahalanobis2(p, b.fut.double())  # [B, N, F]
            m = b.fut_mask
            for t in range(F):
                out[t].append(d2[..., t][m[..., t]].numpy())
    finally:
        model.sigma_scale.copy_(saved)
    return [np.concatenate(x) if x else np.zeros(0) for x in out]


def scale_for(d2: np.ndarray, levels=LEVELS) -> float:
    """The factor c on the sigmas bringing the coverage of the ``levels`` ellipses closest to nominal."""
    if len(d2) == 0:
        return 1.0
    d2 = np.sort(d2)
    r2 = np.array([gaussian.ellipse_radius2(p) for p in levels])
    # coverage at factor c: fraction of d2 / c^2 <= r2
    inside = np.searchsorted(d2, r2[None, :] * GRID[:, None] ** 2, side="right") / len(d2)  # [grid, levels]
    miss = np.abs(inside - np.asarray(levels)[None, :]).max(1)
    return float(GRID[int(np.argmin(miss))])


def fit_sigma_scale(model, ds, indices) -> np.ndarray:
    """One factor per future step, fitted on scenes ``indices`` (the validation split)."""
    return np.array([scale_for(d2) for d2 in mahalanobis_by_step(model, ds, indices)])


def calibrate_checkpoint(checkpoint: str | Path, ds, indices) -> np.ndarray:
    """Fit the factors on scenes ``indices`` and write them into the checkpoint (atomically: temporary file,
    then renamed). Fitted on the uncalibrated model, so calibrating twice gives the same file."""
    checkpoint = Path(checkpoint)
    scale = fit_sigma_scale(load_model(checkpoint), ds, indices)
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    ck["state_dict"][STATE_PREFIX + "sigma_scale"] = torch.tensor(scale, dtype=torch.float32)
    ck.setdefault("hyper_parameters", {})["calibration"] = {
        "method": "sigma factor per future step, 68% / 95% coverage matched on held-out scenes",
        "scenes": int(len(indices)), "sigma_scale": [round(float(x), 4) for x in scale]}
    tmp = checkpoint.with_name(f".{checkpoint.name}.tmp-{os.getpid()}")
    torch.save(ck, tmp)
    os.replace(tmp, checkpoint)
    return scale
