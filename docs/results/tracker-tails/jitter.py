"""Per-scene tracker jitter: the median |second difference| of the history positions (m) over every point
of the scene's vehicles observed with both neighbours (the statistic of scripts/track_noise.py, per scene).
A tracker property any predictor can compute at t0 from the histories alone."""
from __future__ import annotations

import numpy as np
import torch

from gstcn.data.batching import collate_scenes


def scene_jitter(ds, idx, batch: int = 256) -> np.ndarray:
    out = []
    for s in range(0, len(idx), batch):
        b = collate_scenes(ds, np.asarray(idx[s:s + batch]))
        h = b.hist
        d2 = torch.linalg.norm(h[:, :, 2:] - 2 * h[:, :, 1:-1] + h[:, :, :-2], dim=-1)
        ok = b.hist_mask[:, :, 2:] & b.hist_mask[:, :, 1:-1] & b.hist_mask[:, :, :-2] & b.veh_mask[..., None]
        for i in range(len(h)):
            v = d2[i][ok[i]]
            out.append(float(v.median()) if len(v) else float("nan"))
    return np.array(out)


if __name__ == "__main__":
    # the numbers of prereg.md's dropped first idea: per recording group, the median of its scenes' jitter
    #   python docs/results/tracker-tails/jitter.py runs/partial.npz:train runs/g-merge-no-east.npz:train \
    #       runs/g-us101-lf.npz:all
    import sys

    from gstcn.data.scenes import SceneDataset

    for item in sys.argv[1:]:
        path, _, split = item.rpartition(":")
        ds = SceneDataset.load(path)
        idx = ds.indices(split)
        j = scene_jitter(ds, idx)
        g, _ = ds.recording_groups()
        grp = g[ds.sc_rec[idx]]
        meds = sorted(float(np.median(j[grp == q])) for q in np.unique(grp))
        print(f"{item}: {len(idx)} scenes, {len(meds)} recording groups, median jitter per group (m): "
              + " / ".join(f"{m:.4f}" for m in meds))
