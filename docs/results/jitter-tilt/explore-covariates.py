"""Explored after the jitter tilt's decision, on its two fitting pools only, not put to a rule: the covariance
tilted by other statistics of each vehicle beside (or instead of) its history jitter j, at every step: its
speed at t0 (v, the last two history points, at least 1 m/s) and the number of vehicles in its scene (n).
Each covariate x enters as (x / x_ref)^(2 c_h) (x_ref its pool's geometric mean), the c_h fitted with the dof
by maximum likelihood, scored nested as explore-axis.py. Run from the repository root (20 s; output:
explore-covariates.txt):

    python docs/results/jitter-tilt/explore-covariates.py"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import minimize

from gstcn import gaussian
from gstcn.data.batching import scene_loader
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
from gstcn.models.common import history_jitter
from gstcn.training.calibrate import RAW_BOUNDS

HORIZONS = [4, 9, 14, 19, 24]
SETS = ([], ["j"], ["v"], ["j", "v"], ["n"], ["j", "n"])


def rows(run: str, data: str) -> dict:
    """The test split's vehicles of ``data`` under ``run``'s best.ckpt: d2 [vehicles, F] and the covariates."""
    m, ds = load_model(f"runs/{run}/checkpoints/best.ckpt").eval(), SceneDataset.load(data)
    out = {k: [] for k in ("d2", "j", "v", "n")}
    for b in scene_loader(ds, ds.indices("test"), 128):
        with torch.no_grad():
            d2 = gaussian.mahalanobis2(m(*b.inputs).double(), b.fut.double())
        keep, h, hm = b.veh_mask.numpy(), b.hist.double(), b.hist_mask
        speed = (h[..., -1, :] - h[..., -2, :]).norm(dim=-1) / 0.2
        speed = torch.where(hm[..., -1] & hm[..., -2], speed.clamp(min=1.0), torch.full_like(speed, float("nan")))
        out["d2"].append(torch.where(b.fut_mask, d2, torch.full_like(d2, float("nan"))).numpy()[keep])
        out["j"].append(history_jitter(b.hist, b.hist_mask).double().numpy()[keep])
        out["v"].append(speed.numpy()[keep])
        out["n"].append(np.broadcast_to(b.veh_mask.sum(1, keepdim=True).numpy(), keep.shape)[keep].astype(float))
    return {k: np.concatenate(v) for k, v in out.items()}


def joined(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def logs(P: dict, names, refs: dict) -> list[np.ndarray]:
    """log(x / x_ref) per covariate, 0 where a vehicle has none (NaN)."""
    return [np.where(np.isnan(P[k]), 0.0, np.log(np.where(np.isnan(P[k]), 1.0, P[k])) - refs[k]) for k in names]


def nll_points(v: float, d2: np.ndarray, lf: np.ndarray) -> np.ndarray:
    """The t's dof part at d2 / f plus log f (covariance times f = exp(lf)); terms no fit changes left out."""
    return np.log((v - 2) / v) + (v / 2 + 1) * np.log1p(d2 * np.exp(-lf) / (v - 2)) + lf


def at_step(P: dict, xs: list[np.ndarray], h: int):
    ok = ~np.isnan(P["d2"][:, h])
    return P["d2"][ok, h], [x[ok] for x in xs]


def log_factor(p, xs, like) -> np.ndarray:
    return sum((2 * p[1 + i] * x for i, x in enumerate(xs)), np.zeros_like(like))


def fit(P: dict, names) -> tuple[list, dict]:
    refs = {k: float(np.nanmean(np.log(P[k]))) for k in names}
    xs, out = logs(P, names, refs), []
    for h in range(P["d2"].shape[1]):
        d2, x = at_step(P, xs, h)

        def nll(p, d2=d2, x=x):
            return float(np.mean(nll_points(2 + math.exp(float(np.clip(p[0], *RAW_BOUNDS))), d2, log_factor(p, x, d2))))

        out.append(minimize(nll, [math.log(3.0)] + [0.0] * len(names), method="Nelder-Mead",
                            options={"maxiter": 8000, "xatol": 1e-6, "fatol": 1e-10}).x)
    return out, refs


def score(P: dict, names, fitted) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step: the NLL summed over the points, their number, how many inside the 68% ellipse."""
    params, refs = fitted
    xs, F = logs(P, names, refs), P["d2"].shape[1]
    nll, n, hits = np.zeros(F), np.zeros(F), np.zeros(F)
    for h in range(F):
        d2, x = at_step(P, xs, h)
        v = 2 + math.exp(float(np.clip(params[h][0], *RAW_BOUNDS)))
        lf = log_factor(params[h], x, d2)
        nll[h], n[h] = nll_points(v, d2, lf).sum(), len(d2)
        hits[h] = (d2 * np.exp(-lf) <= float(gaussian.ellipse_radius2(0.68, torch.tensor([v])).item())).sum()
    return nll, n, hits


def nested(us: list[dict], mm: list[dict], names) -> list[tuple]:
    out = []
    for own, other in ((us, mm), (mm, us)):
        tot = [0, 0, 0]
        for k, P in enumerate(own):
            parts = score(P, names, fit(joined([q for i, q in enumerate(own) if i != k] + other), names))
            tot = [a + b for a, b in zip(tot, parts)]
        nll, n, hits = tot
        out.append((nll / n, hits / n, nll.sum() / n.sum()))
    return out


def main() -> None:
    us = [rows(f"cf4-{k}", f"runs/g-us101-f4-{k}.npz") for k in range(4)]
    mm = [rows(f"mf2-{k}", f"runs/mf/g-merge-f2-{k}.npz") for k in range(2)]
    base = None
    for names in SETS:
        r = nested(us, mm, names)
        base = base or r
        cells = [" / ".join(f"{100 * c[1][h]:.1f}" for h in HORIZONS) for c in r]
        print(f"{'+'.join(names) or 'dof alone'}: nested NLL US-101 {r[0][2]:.4f}, MONA-Merge {r[1][2]:.4f}; "
              f"68% at 1..5 s US-101 {cells[0]}, MONA-Merge {cells[1]}")
        if names:
            for site, i in (("US-101", 0), ("MONA-Merge", 1)):
                d = (r[i][0] - base[i][0])[::2]
                print(f"   against the dof alone, per step 0.2, 0.6 .. 5 s, {site}: {' '.join(f'{x:+.3f}' for x in d)}")


if __name__ == "__main__":
    main()
