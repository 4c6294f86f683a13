"""Figures: predicted distributions for one scene (past dashed, ground truth solid, density as colour), and
the reliability diagram of a report (observed against nominal ellipse coverage)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data.batching import collate_scenes
from ..data.scenes import SceneDataset
from ..gaussian import density, fixed_dof
from ..spec import LANE_WIDTH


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
    dof = fixed_dof(model)  # a Student-t model's tails, drawn as they are
    dens = density(p[b.veh_mask[0].numpy()], gx, gy, None if dof is None else dof.numpy())
    fig, ax = plt.subplots(figsize=(14, 4))
    ax.imshow(np.log1p(dens * 50), extent=(lo[0], hi[0], lo[1], hi[1]), origin="lower", aspect="auto",
              cmap="Blues")
    origin = b.origin[0].numpy()
    for k in range(int(np.floor((lo[1] + origin[1]) / LANE_WIDTH)), int(np.ceil((hi[1] + origin[1]) / LANE_WIDTH)) + 1):
        ax.axhline(k * LANE_WIDTH - origin[1], color="0.6", lw=0.8, ls=(0, (8, 8)))  # 12 ft lane lines
    for n in range(hist.shape[0]):
        c = "C3" if n == int(b.centre[0]) else "k"
        ax.plot(hist[n, hm[n], 0], hist[n, hm[n], 1], ls="--", color=c, lw=1.2)
        ax.plot(fut[n, fm[n], 0], fut[n, fm[n], 1], ls="-", color=c, lw=1.2)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])  # lat grows to the right of travel: draw it downwards
    ax.set_xlabel("longitudinal (m, relative to the centre vehicle at t0)")
    ax.set_ylabel("lateral (m)")
    ax.set_title(title or f"scene {scene}: past (dashed), ground truth (solid), predicted density (colour)")
    return _save(fig, out)


def plot_reliability(report: dict, out: str | Path, horizons=None) -> Path:
    """One panel per model: the fraction of true positions inside the predicted ellipse against its nominal
    probability, one line per horizon (``report["results"][model]["mean"]["coverage"]`` from
    ``evaluate_all``). On the diagonal: calibrated; below: overconfident; above: underconfident."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = [(n, r["mean"]) for n, r in report["results"].items() if "coverage" in r["mean"]]
    fig, axes = plt.subplots(1, max(len(models), 1), figsize=(3.6 * max(len(models), 1), 3.6), squeeze=False)
    for ax, (name, m) in zip(axes[0], models):
        levels = sorted(float(k) for k in m["coverage"])
        hs = m["horizons_s"]
        for i, h in enumerate(hs):
            if horizons is not None and h not in horizons:
                continue
            obs = [m["coverage"][f"{p:g}"][i] for p in levels]
            ax.plot(levels, obs, marker=".", label=f"{h:g} s", color=plt.cm.viridis(i / max(len(hs) - 1, 1)))
        ax.plot([0, 1], [0, 1], color="0.5", ls="--", lw=1)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_title(f"{name} (NLL {m['nll']:.2f})", fontsize=9)
        ax.set_xlabel("nominal probability of the ellipse")
        ax.legend(fontsize=7, loc="upper left")
    axes[0][0].set_ylabel("true positions inside")
    fig.suptitle(f"Calibration on {report.get('scenes', '?')} {report.get('split', '')} scenes "
                 "(below the diagonal: overconfident)", fontsize=9)
    return _save(fig, out)


def _save(fig, out: str | Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
