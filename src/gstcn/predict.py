"""Predictions in the SOURCE coordinates and units of the input, from a file or from in-memory arrays."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from .data.batching import scene_loader
from .data.scenes import SPLITS, SceneDataset
from .data.tracks import SourceTransform


def covariance(params: np.ndarray) -> np.ndarray:
    """[..., 5] Gaussian parameters -> [..., 2, 2] covariance matrices."""
    sx, sy, rho = params[..., 2], params[..., 3], params[..., 4]
    c = np.empty(params.shape[:-1] + (2, 2))
    c[..., 0, 0] = sx * sx
    c[..., 1, 1] = sy * sy
    c[..., 0, 1] = c[..., 1, 0] = rho * sx * sy
    return c


@torch.no_grad()
def predict_dataset(model, ds: SceneDataset, split: str | None = "test", batch_size: int = 128) -> pd.DataFrame:
    """One row per scene / vehicle / future step: ids, frames, mean and covariance in source coordinates.

    For NGSIM sources the mean is the FRONT bumper (Local_X, Local_Y in feet), like the raw file; for
    CommonRoad the centre (x, y in metres)."""
    model.eval()
    cfg = ds.config
    idx = ds.indices(split) if split != "all" else np.arange(len(ds))
    parts = []
    for b in scene_loader(ds, idx, batch_size):
        p = model(b["hist"], b["hist_mask"], b["veh_mask"]).double().numpy()
        vm = b["veh_mask"].numpy()
        bi, ni = np.nonzero(vm)
        track = b["track"].numpy()[bi, ni]
        prm = p[bi, ni]  # [M, F, 5]
        origin = b["origin"].numpy()[bi]
        road_mu = prm[..., :2] + origin[:, None, :]
        cov = covariance(prm)
        scene = b["scene"].numpy()[bi]
        t0 = ds.sc_t0[scene]
        rec = ds.trk_rec[track]
        F = prm.shape[1]
        for r in np.unique(rec):
            sel = rec == r
            name = ds.recordings[r]
            tf = ds.transforms[name]
            length = ds.trk_length[track[sel]][:, None]
            mu_src = tf.road_to_source(road_mu[sel], length)
            cov_src = tf.cov_to_source(cov[sel])
            m = int(sel.sum())
            steps = np.arange(1, F + 1)
            parts.append(pd.DataFrame({
                "scene": np.repeat(scene[sel], F), "recording": name,
                "vehicle_id": np.repeat(ds.trk_vid[track[sel]], F),
                "is_centre": np.repeat(ni[sel] == ds.sc_centre[scene[sel]], F),
                "t0_frame": np.repeat(t0[sel], F), "step": np.tile(steps, m),
                "frame": (t0[sel][:, None] + steps[None, :] * cfg.step).ravel(),
                f"mu_{tf.axes[0]}": mu_src[..., 0].ravel(), f"mu_{tf.axes[1]}": mu_src[..., 1].ravel(),
                f"cov_{tf.axes[0]}{tf.axes[0]}": cov_src[..., 0, 0].ravel(),
                f"cov_{tf.axes[0]}{tf.axes[1]}": cov_src[..., 0, 1].ravel(),
                f"cov_{tf.axes[1]}{tf.axes[1]}": cov_src[..., 1, 1].ravel(), "units": tf.units,
            }))
    if not parts:
        raise ValueError(f"no scenes in split {split!r}")
    return pd.concat(parts, ignore_index=True)


def write_predictions(df: pd.DataFrame, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    if out.suffix.lower() == ".parquet":
        df.to_parquet(tmp, index=False)
    elif out.suffix.lower() == ".csv":
        df.to_csv(tmp, index=False)
    else:
        raise ValueError(f"{out}: use a .csv or .parquet file name")
    tmp.replace(out)
    return out


@torch.no_grad()
def predict_arrays(model, history: np.ndarray, mask: np.ndarray | None = None,
                   transform: SourceTransform | None = None, lengths: np.ndarray | None = None,
                   centre: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Predict one scene given in memory.

    history [N, T, 2]: past positions at 5 Hz, the last point at t0 (NaN or ``mask`` False where
    missing; every vehicle must be observed at t0). With ``transform`` the positions are in the source's
    coordinates (e.g. NGSIM feet, front bumper, with ``lengths`` in metres) and so are the results;
    otherwise road frame metres. The vehicles should be in the canonical order (see data.scenes).
    Returns mean [N, F, 2] and covariance [N, F, 2, 2].
    """
    h = np.asarray(history, float)
    if h.ndim != 3 or h.shape[-1] != 2:
        raise ValueError(f"history must be [N, T, 2], got {h.shape}")
    m = ~np.isnan(h).any(-1) if mask is None else np.asarray(mask, bool) & ~np.isnan(h).any(-1)
    if not m[:, -1].all():
        raise ValueError("every vehicle must be observed at the last history point (t0)")
    lengths = np.zeros(len(h)) if lengths is None else np.asarray(lengths, float)
    road = transform.source_to_road(h, lengths[:, None]) if transform is not None else h
    origin = road[centre, -1].copy()
    rel = road - origin
    from .data.batching import _fill_history

    rel = _fill_history(np.where(m[..., None], rel, np.nan)[None], m[None])[0]
    p = model(torch.tensor(rel[None], dtype=torch.float32), torch.tensor(m[None]),
              torch.ones(1, len(h), dtype=torch.bool))[0].double().numpy()
    mu = p[..., :2] + origin
    cov = covariance(p)
    if transform is not None:
        mu = transform.road_to_source(mu, lengths[:, None])
        cov = transform.cov_to_source(cov)
    return mu, cov


__all__ = ["predict_dataset", "predict_arrays", "write_predictions", "SPLITS"]
