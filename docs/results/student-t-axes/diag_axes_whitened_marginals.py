"""For a model trained with --distribution student-t-axes: per horizon, the share of the whitened errors
z_a (along, over sigma_x) and z_b (across given along) inside each axis's own 68% interval of its t: which
axis a 68% ellipse miss comes from. A diagnostic recorded in README.md.

    python docs/results/student-t-axes/diag_axes_whitened_marginals.py CHECKPOINT DATA.npz:SPLIT [...]
"""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))
from scipy import stats
from gstcn import gaussian
from gstcn.data.batching import scene_loader
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
torch.set_num_threads(1)
model = load_model(sys.argv[1]).eval()
dof = gaussian.fixed_dof(model).numpy()
for data, split in [(a.split(":")[0], a.split(":")[1]) for a in sys.argv[2:]]:
    ds = SceneDataset.load(data); idx = ds.indices(split)[:3000]
    A, B = [], []
    with torch.no_grad():
        for b in scene_loader(ds, idx, 128):
            p = model(*b.inputs).double()
            za, zb, _ = gaussian.whitened(p, b.fut.double())
            m = (b.fut_mask & b.veh_mask[..., None]).numpy()
            A.append(np.where(m, za.numpy(), np.nan).reshape(-1, za.shape[-1])); B.append(np.where(m, zb.numpy(), np.nan).reshape(-1, zb.shape[-1]))
    A, B = np.concatenate(A), np.concatenate(B)
    row = []
    for s in (4, 9, 14, 19, 24):
        ok = ~np.isnan(A[:, s]); r = []
        for Z, v in ((A, dof[s, 0]), (B, dof[s, 1])):
            q = stats.t.ppf(0.84, v) * np.sqrt((v - 2) / v)
            r.append(100 * np.mean(np.abs(Z[ok, s]) < q))
        row.append(f"{r[0]:.1f}/{r[1]:.1f}")
    print(f"{data}:{split} marginal 68% along/across 1..5 s: {'  '.join(row)}")
