"""Per horizon, the share of the errors along and across (each over its predicted sigma) inside the
model's marginal 68% interval, and their median |z| against the t's: whether a 68% ellipse miss is one of
the axes' scales or of their joint shape. A diagnostic behind prereg.md.

    python docs/results/student-t-axes/diag_axes_marginals.py CHECKPOINT DATA.npz:SPLIT [...]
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
ck = sys.argv[1]
model = load_model(ck).eval()
dof = gaussian.fixed_dof(model).numpy()
for data, split in [(a.split(":")[0], a.split(":")[1]) for a in sys.argv[2:]]:
    ds = SceneDataset.load(data); idx = ds.indices(split)[:3000]
    ZX, ZY, M = [], [], []
    with torch.no_grad():
        for b in scene_loader(ds, idx, 128):
            out = model(*b.inputs).double()
            e = (b.fut.double() - out[..., :2])
            zx = (e[..., 0] / out[..., 2]).numpy(); zy = (e[..., 1] / out[..., 3]).numpy()
            m = (b.fut_mask & b.veh_mask[..., None]).numpy()
            ZX.append(np.where(m, zx, np.nan).reshape(-1, zx.shape[-1])); ZY.append(np.where(m, zy, np.nan).reshape(-1, zy.shape[-1]))
    ZX, ZY = np.concatenate(ZX), np.concatenate(ZY)
    print(f"== {data}:{split}")
    for s in (4, 9, 14, 19, 24):
        v = dof[s]; q = stats.t.ppf(0.84, v) * np.sqrt((v - 2) / v)  # marginal 68% interval of the t with unit variance
        ok = ~np.isnan(ZX[:, s]); fx = np.mean(np.abs(ZX[ok, s]) < q); fy = np.mean(np.abs(ZY[ok, s]) < q)
        rx = np.nanmedian(np.abs(ZX[:, s])) / (stats.t.ppf(0.75, v) * np.sqrt((v - 2) / v))
        ry = np.nanmedian(np.abs(ZY[:, s])) / (stats.t.ppf(0.75, v) * np.sqrt((v - 2) / v))
        print(f"  {(s+1)/5:.0f}s dof {v:.2f}  marginal 68%: along {100*fx:5.1f}  across {100*fy:5.1f}   median|z|/expected: along {rx:.2f} across {ry:.2f}")
