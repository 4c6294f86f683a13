"""The model's frame, and the one pair of functions that take positions into it and predictions out.

Model frame (``spec.MODEL_FRAME``): road-frame metres (x = lon along the direction of travel, y = lat to
its right) relative to the scene origin, the centre vehicle's position at t0. Every path into a model
goes through :func:`to_model_frame` (the training batches, ``predict_arrays``, the online predictor) and
every prediction comes back through :func:`from_model_frame`, optionally all the way to a source's own
coordinates and units with its :class:`~gstcn.data.tracks.SourceTransform`.

Missing history points (a vehicle seen only from some point on, or inside a gap) are filled with the
nearest observed point (back-filled before the first observation, forward-filled inside holes), so the
displacement input is 0 there; the history mask keeps them marked, and the graph gives them no edges.
"""
from __future__ import annotations

import numpy as np

from ..gaussian import covariance
from .tracks import SourceTransform


def fill_history(hist: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[..., T, 2] positions, [..., T] observed -> positions with every missing point replaced by the
    previous observed one, or the next one before the first observation; 0 where nothing is observed."""
    T = hist.shape[-2]
    steps = np.arange(T)
    nxt = np.minimum.accumulate(np.where(mask, steps, T - 1)[..., ::-1], axis=-1)[..., ::-1]
    prv = np.maximum.accumulate(np.where(mask, steps, -1), axis=-1)
    src = np.where(prv >= 0, prv, nxt)
    return np.nan_to_num(np.take_along_axis(hist, src[..., None].repeat(2, -1), axis=-2))


def to_model_frame(hist: np.ndarray, mask: np.ndarray, centre: np.ndarray, transform: SourceTransform | None = None,
                   lengths: np.ndarray | None = None, future: np.ndarray | None = None):
    """Positions -> model inputs.

    hist [B, N, T, 2] (NaN or ``mask`` False where missing), mask [B, N, T], centre [B] (index of the centre
    vehicle, observed at t0 = the last point). With ``transform`` the positions are in the source's own
    coordinates (``lengths`` [B, N] in metres for front-bumper sources), otherwise road-frame metres.
    Returns (model-frame history with missing points filled [B, N, T, 2], origin [B, 2] in road metres),
    and with ``future`` [B, N, F, 2] (road metres) also the future in the model frame, 0 where missing."""
    h = np.asarray(hist, float)
    if transform is not None:
        ln = np.zeros(h.shape[:2]) if lengths is None else np.asarray(lengths, float)
        h = transform.source_to_road(h, ln[..., None])
    b = np.arange(h.shape[0])
    centre = np.asarray(centre, np.int64)
    origin = h[b, centre, -1]
    if not (np.asarray(mask, bool)[b, centre, -1].all() and np.isfinite(origin).all()):
        raise ValueError("the centre vehicle of every scene must be observed at t0 (the last history point)")
    rel = fill_history(np.where(mask[..., None], h - origin[:, None, None, :], np.nan), mask)
    if future is None:
        return rel, origin
    return rel, origin, np.nan_to_num(np.asarray(future, float) - origin[:, None, None, :])


def from_model_frame(params: np.ndarray, origin: np.ndarray, transform: SourceTransform | None = None,
                     lengths: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Predictions [..., F, 5] in the model frame -> means [..., F, 2] and covariances [..., F, 2, 2].

    ``origin`` [..., 2] (road metres) broadcasts against params.shape[:-2]. Without ``transform`` the
    results are road-frame metres, with it the source's coordinates and units (``lengths`` [...] metres,
    for front-bumper sources)."""
    p = np.asarray(params, float)
    mu = p[..., :2] + np.asarray(origin, float)[..., None, :]
    cov = covariance(p)
    if transform is not None:
        ln = np.zeros(p.shape[:-2]) if lengths is None else np.asarray(lengths, float)
        road_mu = mu
        mu = transform.road_to_source(road_mu, np.broadcast_to(ln, p.shape[:-2])[..., None])
        cov = transform.cov_to_source(cov, road=road_mu)  # (a Frenet frame's Jacobian depends on the mean)
    return mu, cov
