"""How far a track moves away from its two-point constant velocity within 1 s, along and across the road.

For every point t of every track of a prepared dataset: |p(t + 1 s) - p(t) - k (p(t) - p(t - 1 step))| with k
the steps in 1 s, along (lon) and across (lat) the road, and its quantiles. A model-free look at how quiet a
source's tracks are, e.g. whether simulated lane keepers move sideways at all (docs/results/lane-wander).

    python scripts/track_cv_error.py runs/sim-wander.npz runs/mona-east-a.npz:C-DEU_MONAEast [--lane-keepers]

``PATH:SITE`` keeps the tracks of one site; ``--lane-keepers`` only the points whose lane is the same at
t - 1 step, t and t + 1 s.
"""
from __future__ import annotations

import argparse

import numpy as np

from gstcn.data.scenes import SceneDataset
from gstcn.evaluation.metrics import cv_points, cv_residual_1s, cv_residual_1s_valid

QUANTILES = (0.5, 0.68, 0.9, 0.95)


def track_cv_errors(ds: SceneDataset, site: str | None = None, lane_keepers: bool = False,
                    hz: float = 5.0) -> np.ndarray:
    """[points, 2] |error| along, across the road of the two-point CV 1 s ahead, over the dataset's tracks."""
    k = max(1, round(hz))
    sites = ds.recording_sites()
    out = []
    for i in range(len(ds.trk_vid)):
        if site and sites[ds.trk_rec[i]] != site:
            continue
        o, n = ds.trk_off[i], ds.trk_len[i]
        if n < k + 2:
            continue
        p, v, lane = ds.pos[o:o + n], ds.valid[o:o + n], ds.lane[o:o + n]
        ok = cv_residual_1s_valid(v, k)
        if lane_keepers:
            before, now, later = cv_points(lane, k)
            ok &= (now == before) & (later == before)
        out.append(np.abs(cv_residual_1s(p, k))[ok])
    return np.concatenate(out) if out else np.zeros((0, 2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", help="prepared .npz, optionally PATH:SITE")
    ap.add_argument("--lane-keepers", action="store_true", help="only points that keep their lane")
    a = ap.parse_args(argv)
    for spec in a.data:
        path, _, site = spec.partition(":")
        e = track_cv_errors(SceneDataset.load(path), site or None, a.lane_keepers)
        if not len(e):
            print(f"{spec}: no track points")
            continue
        along, across = (" / ".join(f"{x:.3f}" for x in np.quantile(e[:, c], QUANTILES)) for c in (0, 1))
        print(f"{spec}: {len(e):,} points; |error| at quantiles {' / '.join(map(str, QUANTILES))}: "
              f"along {along} m, across {across} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
