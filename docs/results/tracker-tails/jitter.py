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
