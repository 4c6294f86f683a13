"""Explored after the jitter tilt's decision, on its two fitting pools only (the 590 cross-fitted US-101 windows
of runs/cf4-k, MONA-Merge's held-out halves of runs/mf2-k), not put to a rule: the tilt with a slope per axis
(sigma_along (j / j_ref)^a_h, sigma_across (j / j_ref)^b_h) at every step, against one slope for both axes at
every step ("iso") and the dof alone, each fitted with the dof by maximum likelihood (the full bivariate-t NLL)
and scored nested: a US-101 fold with the fit on the other three folds plus MONA-Merge, a MONA-Merge half with
the fit on the other half plus US-101. Why it was looked at: on MONA-East the tilted recipe's ellipses are too
wide along the lanes and about right across them (cal-mona-b-calibration-axes.csv beside this file).
Run from the repository root (20 s; output: explore-axis.txt):

    python docs/results/jitter-tilt/explore-axis.py"""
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

HORIZONS = [4, 9, 14, 19, 24]  # steps of 1..5 s
PARAMS = {"dof": 1, "iso": 2, "axis": 3}  # free parameters per step: raw dof, then the slopes


def rows(run: str, data: str) -> dict:
    """The test split's vehicles of ``data`` under ``run``'s best.ckpt: each step's errors along / across in
    units of its sigmas (nx, ny), rho, and each vehicle's history jitter j."""
    m, ds = load_model(f"runs/{run}/checkpoints/best.ckpt").eval(), SceneDataset.load(data)
    out = {k: [] for k in ("nx", "ny", "rho", "j")}
    for b in scene_loader(ds, ds.indices("test"), 128):
        with torch.no_grad():
            p = m(*b.inputs).double()
        f, keep = b.fut.double(), b.veh_mask.numpy()
        nan = torch.full_like(f[..., 0], float("nan"))
        for k, axis in (("nx", 0), ("ny", 1)):
            z = (f[..., axis] - p[..., axis]) / p[..., 2 + axis].clamp(min=gaussian.MIN_SIGMA)
            out[k].append(torch.where(b.fut_mask, z, nan).numpy()[keep])
        out["rho"].append(p[..., 4].numpy()[keep])
        out["j"].append(history_jitter(b.hist, b.hist_mask).double().numpy()[keep])
    return {k: np.concatenate(v) for k, v in out.items()}


def joined(parts: list[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def slopes(p, mode: str) -> tuple[float, float]:
    if mode == "dof":
        return 0.0, 0.0
    return (p[1], p[2]) if mode == "axis" else (p[1], p[1])


def d2_nll(v, nx, ny, rho, u, a, b):
    """(d2 under the tilted sigmas, the NLL per point: the t's dof part plus half the log-determinant's change)."""
    ex, ey = nx * np.exp(-a * u), ny * np.exp(-b * u)
    d2 = (ex * ex + ey * ey - 2 * rho * ex * ey) / np.maximum(1 - rho * rho, 1e-6)
    return d2, np.log((v - 2) / v) + (v / 2 + 1) * np.log1p(d2 / (v - 2)) + (a + b) * u


def log_jitter(P: dict, log_ref: float) -> np.ndarray:
    has = ~np.isnan(P["j"])
    return np.where(has, np.log(np.where(has, P["j"], 1.0)) - log_ref, 0.0)


def step(P: dict, u: np.ndarray, h: int):
    ok = ~np.isnan(P["nx"][:, h])
    return P["nx"][ok, h], P["ny"][ok, h], P["rho"][ok, h], u[ok]


def fit(P: dict, mode: str) -> tuple[np.ndarray, float]:
    """Per step (dof, a, b) by maximum likelihood; j_ref = exp(mean log j) of the pool."""
    log_ref = float(np.mean(np.log(P["j"][~np.isnan(P["j"])])))
    u, out = log_jitter(P, log_ref), []
    for h in range(P["nx"].shape[1]):
        x = step(P, u, h)

        def nll(p, x=x):
            v = 2 + math.exp(float(np.clip(p[0], *RAW_BOUNDS)))
            return float(np.mean(d2_nll(v, *x, *slopes(p, mode))[1]))

        r = minimize(nll, [math.log(3.0), 0.0, 0.0][:PARAMS[mode]], method="Nelder-Mead",
                     options={"maxiter": 6000, "xatol": 1e-6, "fatol": 1e-10})
        out.append((2 + math.exp(float(np.clip(r.x[0], *RAW_BOUNDS))), *slopes(r.x, mode)))
    return np.array(out), log_ref


def score(P: dict, fitted) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step: the NLL summed over the points, their number, the share inside the 68% ellipse."""
    params, log_ref = fitted
    u, F = log_jitter(P, log_ref), P["nx"].shape[1]
    nll, n, inside = np.zeros(F), np.zeros(F), np.zeros(F)
    for h in range(F):
        v, a, b = params[h]
        d2, pts = d2_nll(v, *step(P, u, h), a, b)
        nll[h], n[h] = pts.sum(), len(pts)
        inside[h] = (d2 <= float(gaussian.ellipse_radius2(0.68, torch.tensor([v])).item())).mean()
    return nll, n, inside


def nested(us: list[dict], mm: list[dict], mode: str):
    """Pooled over the folds of each tracker: per step mean NLL and 68% share."""
    out = []
    for own, other in ((us, mm), (mm, us)):
        nll, n, hits = 0, 0, 0
        for k, P in enumerate(own):
            s, c, inside = score(P, fit(joined([q for i, q in enumerate(own) if i != k] + other), mode))
            nll, n, hits = nll + s, n + c, hits + inside * c
        out.append((nll / n, hits / n, nll.sum() / n.sum()))
    return out


def cells(x: np.ndarray, fmt: str = "{:.1f}", scale: float = 100) -> str:
    return " / ".join(fmt.format(scale * x[h]) for h in HORIZONS)


def main() -> None:
    us = [rows(f"cf4-{k}", f"runs/g-us101-f4-{k}.npz") for k in range(4)]
    mm = [rows(f"mf2-{k}", f"runs/mf/g-merge-f2-{k}.npz") for k in range(2)]
    res = {}
    for mode in PARAMS:
        res[mode] = nested(us, mm, mode)
        (_, cu, nu), (_, cm, nm) = res[mode]
        full = fit(joined(us + mm), mode)[0]
        print(f"{mode}: nested NLL US-101 {nu:.4f}, MONA-Merge {nm:.4f}; 68% at 1..5 s US-101 {cells(cu)}, "
              f"MONA-Merge {cells(cm)}")
        if mode != "dof":
            print(f"   fitted on the whole pool, at 1..5 s: slope along {cells(full[:, 1], '{:+.3f}', 1)}, "
                  f"across {cells(full[:, 2], '{:+.3f}', 1)}")
    for mode in ("iso", "axis"):
        for site, i in (("US-101", 0), ("MONA-Merge", 1)):
            d = res[mode][i][0] - res["dof"][i][0]
            print(f"{mode} - dof, nested NLL per step 0.2..5 s, {site}: {' '.join(f'{x:+.3f}' for x in d)}")


if __name__ == "__main__":
    main()
