"""Figure of predicted distributions for one scene: past dashed, ground truth solid, density as colour."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data.batching import collate_scenes
from ..data.scenes import SceneDataset
from ..gaussian import density


@torch.no_grad()
def plot_scene(model, ds: SceneDataset, scene: int, out: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = collate_scenes(ds, [scene])
    p = model.eval()(*b.inputs)[0].double().numpy()
    hist, fut = b.hist[0].numpy(), b.fut[0].numpy()
    hm, fm = b.hist_mask[0].numpy(), b.fut_mask[0].numpy()
    lo = np.nanmin(np.r_[hist[hm], fut[fm], p[..., :2].reshape(-1, 2)], axis=0) - 5
    hi = np.nanmax(np.r_[hist[hm], fut[fm], p[..., :2].reshape(-1, 2)], axis=0) + 5
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 600), np.linspace(lo[1], hi[1], 160))
    dens = density(p[b.veh_mask[0].numpy()], gx, gy)
    fig, ax = plt.subplots(figsize=(14, 4))
    ax.imshow(np.log1p(dens * 50), extent=(lo[0], hi[0], lo[1], hi[1]), origin="lower", aspect="auto",
              cmap="Blues")
    origin = b.origin[0].numpy()
    for k in range(int(np.floor((lo[1] + origin[1]) / 3.66)), int(np.ceil((hi[1] + origin[1]) / 3.66)) + 1):
        ax.axhline(k * 3.66 - origin[1], color="0.6", lw=0.8, ls=(0, (8, 8)))  # 12 ft lane lines
    for n in range(hist.shape[0]):
        c = "C3" if n == int(b.centre[0]) else "k"
        ax.plot(hist[n, hm[n], 0], hist[n, hm[n], 1], ls="--", color=c, lw=1.2)
        ax.plot(fut[n, fm[n], 0], fut[n, fm[n], 1], ls="-", color=c, lw=1.2)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])  # lat grows to the right of travel: draw it downwards
    ax.set_xlabel("longitudinal (m, relative to the centre vehicle at t0)")
    ax.set_ylabel("lateral (m)")
    ax.set_title(title or f"scene {scene}: past (dashed), ground truth (solid), predicted density (colour)")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
