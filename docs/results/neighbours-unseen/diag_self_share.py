"""How much of a vehicle's own features GSTCN's graph convolution keeps, by speed and site.

With the paper's normalised adjacency (reciprocal distance, self loop, symmetric degree normalisation) a
vehicle's own features enter its graph feature with the weight 1 / degree, degree = 1 + sum_j 1 / max(d_ij,
1 m) over the other vehicles present. Denser traffic dilutes them. Printed per site and centre speed band at
t0: the centres, their mean degree and own share, and the vehicles per scene. (A check of whether that
dilution is what differs in MONA-East's slow traffic, where GSTCN's neighbours do not help it.)

    python docs/results/neighbours-unseen/diag_self_share.py runs/us101-lf.npz:test runs/cross-mona.npz:test
"""
import sys

import numpy as np

from gstcn.data.scenes import SceneDataset

BANDS = [(0, 5), (5, 10), (10, 15), (15, 99)]  # m/s at t0, evaluate's SPEED_BANDS
MAX_SCENES = 4000  # a seeded random sample of larger splits


def main(args):
    for arg in args:
        path, split = arg.rsplit(":", 1)
        ds = SceneDataset.load(path)
        idx = ds.indices(split)
        if len(idx) > MAX_SCENES:
            idx = np.sort(np.random.default_rng(0).choice(idx, MAX_SCENES, replace=False))
        g = ds.gather(idx)
        h, m = g["hist"][:, :, -1], g["hist_mask"][:, :, -1]  # every vehicle at t0
        rows, c = np.arange(len(idx)), g["centre"]
        d = np.linalg.norm(h - h[rows, c][:, None], axis=-1)
        others = m & (np.arange(h.shape[1])[None] != c[:, None])
        deg = 1 + np.where(others, 1 / np.maximum(np.nan_to_num(d, nan=1.0), 1.0), 0.0).sum(1)
        # over the last 0.4 s, as evaluate's speed groups (the centres are observed throughout)
        speed = np.linalg.norm(g["hist"][rows, c, -1] - g["hist"][rows, c, -3], axis=-1) * ds.config.hz / 2
        n = m.sum(1)
        print(f"{path} {split}: {len(idx)} scenes, {n.mean():.1f} vehicles per scene")
        for lo, hi in BANDS:
            k = (speed >= lo) & (speed < hi)
            if k.any():
                print(f"  {lo}-{hi} m/s: {k.sum():5d} centres, degree {deg[k].mean():.2f}, own share "
                      f"{np.mean(1 / deg[k]):.2f}, {n[k].mean():.1f} vehicles per scene")


if __name__ == "__main__":
    main(sys.argv[1:])
