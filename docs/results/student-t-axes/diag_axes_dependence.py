"""How much the whitened along / across errors of a model move together: per horizon, the Spearman
correlation of |z_a| and |z_b| (z = L^-1 (x - mu), L the predicted covariance's Cholesky factor), and what a
bivariate t of the model's dof gives (independent axes: 0). A diagnostic behind prereg.md.

    python docs/results/student-t-axes/diag_axes_dependence.py CHECKPOINT DATA.npz:SPLIT [...]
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
rng = np.random.default_rng(0)
for data, split in [(a.split(":")[0], a.split(":")[1]) for a in sys.argv[2:]]:
    ds = SceneDataset.load(data); idx = ds.indices(split)[:3000]
    A, B = [], []
    with torch.no_grad():
        for b in scene_loader(ds, idx, 128):
            p = model(*b.inputs).double()
            za = (b.fut.double()[..., 0] - p[..., 0]) / p[..., 2]
            ny = (b.fut.double()[..., 1] - p[..., 1]) / p[..., 3]
            zb = (ny - p[..., 4] * za) / torch.sqrt(1 - p[..., 4] ** 2)
            m = (b.fut_mask & b.veh_mask[..., None]).numpy()
            A.append(np.where(m, za.numpy(), np.nan).reshape(-1, za.shape[-1])); B.append(np.where(m, zb.numpy(), np.nan).reshape(-1, zb.shape[-1]))
    A, B = np.concatenate(A), np.concatenate(B)
    out = []
    for s in (4, 9, 14, 19, 24):
        ok = ~np.isnan(A[:, s])
        out.append(f"{stats.spearmanr(np.abs(A[ok, s]), np.abs(B[ok, s]))[0]:.3f}")
    print(f"{data}:{split} spearman(|z_along|,|z_across|) 1..5 s: {' '.join(out)}")
for v in dof[[4, 9, 14, 19, 24]]:
    n = 200000; w = np.sqrt(v / rng.chisquare(v, n)); z = rng.standard_normal((n, 2)) * w[:, None]
    print(f"reference bivariate t dof {v:.2f}: {stats.spearmanr(np.abs(z[:, 0]), np.abs(z[:, 1]))[0]:.3f}; independent: 0")
