"""How noisy and how easy to extrapolate the tracks of prepared datasets are: per dataset split, the median
|second difference| of the history positions (step-to-step jitter; along and across the road too) and
the centre vehicles' two-point constant-velocity error at 0.2 s, 1 s and 5 s, optionally after smoothing
every track as ``gstcn train --smooth`` does (``--sigma`` kernel steps; ``apart``: history and future each on
its own, ``whole``: each track as one). The statistics behind docs/results/smooth-whole/prereg.md.

    python scripts/track_noise.py runs/us101-lf.npz:train runs/mona-east-a.npz:test [--sigma 1.5 3] [--max 2000]
"""
import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from gstcn.data.batching import collate_scenes
from gstcn.data.scenes import SceneDataset
from gstcn.training.train import smooth_tracks


def jitter(hist, hist_mask, veh_mask):
    """Median |second difference| over the points observed with both neighbours: all, along, across (m)."""
    d2 = hist[:, :, 2:] - 2 * hist[:, :, 1:-1] + hist[:, :, :-2]
    ok = hist_mask[:, :, 2:] & hist_mask[:, :, 1:-1] & hist_mask[:, :, :-2] & veh_mask[..., None]
    return (float(torch.linalg.norm(d2, dim=-1)[ok].median()), float(d2[..., 0].abs()[ok].median()),
            float(d2[..., 1].abs()[ok].median()))


def cv_errors(hist, fut, centre, hz, seconds=(0.2, 1.0, 5.0)):
    """RMSE of the centre vehicles' two-point constant-velocity extrapolation at those seconds (m); the
    centre vehicle is observed at every point of every scene."""
    c = torch.arange(len(hist))
    h, f = hist[c, centre], fut[c, centre]
    v = h[:, -1] - h[:, -2]
    steps = [min(max(1, round(s * hz)), fut.shape[2]) for s in seconds]  # (the last point if the future is shorter)
    return [float(torch.linalg.norm(h[:, -1] + v * k - f[:, k - 1], dim=-1).pow(2).mean().sqrt()) for k in steps]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", metavar="DATA.npz:SPLIT")
    ap.add_argument("--sigma", type=float, nargs="*", default=[], help="also smoothed with these kernel widths")
    ap.add_argument("--max", type=int, default=2000, help="scenes per set (the first ones of the split)")
    a = ap.parse_args(argv)
    for item in a.sets:
        path, _, split = item.rpartition(":")
        ds = SceneDataset.load(path)
        idx = ds.indices(split)[: a.max]
        b = collate_scenes(ds, idx)
        variants = [("raw", None, False)]
        variants += [(f"{m} {s:g}", s, m == "whole") for s in a.sigma for m in ("apart", "whole")]
        for name, s, whole in variants:
            h, f = b.hist, b.fut
            if s is not None:
                h, f = smooth_tracks(b.hist, b.hist_mask, b.fut, b.fut_mask, torch.full((len(b),), s), whole)
            j, jx, jy = jitter(h, b.hist_mask, b.veh_mask)
            e = cv_errors(h, f, b.centre, ds.spec.hz)
            print(f"{item:34s} {len(idx):5d} scenes  {name:10s} jitter {j:.4f} m (along {jx:.4f}, across {jy:.4f})  "
                  f"centre two-point CV error 0.2 / 1 / 5 s {e[0]:.3f} / {e[1]:.3f} / {e[2]:.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
