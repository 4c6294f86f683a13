"""The rule of prereg.md beside this file: the recipe's covariance at 0.2 .. 1.0 s tilted by each vehicle's
history jitter, (j / j_ref)^(2 c_h), c_h and the dof fitted jointly on the tracker-tails pool (the 590
cross-fitted US-101 windows of runs/cf4-k, MONA-Merge's held-out halves of runs/mf2-k), against that pool's
refitted dof alone (the recipe's last step). Run from the repository root after docs/results/tracker-tails/:

    python docs/results/jitter-tilt/rule.py [--record]

prints the decision's four checks; with --record also the test sets (after the decision)."""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

from gstcn import gaussian
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
from gstcn.training.calibrate import LEVELS, RAW_BOUNDS, distances_and_jitter, fit_dof, nll_points, share

_spec = importlib.util.spec_from_file_location(
    "crossfit_dof_rule", Path(__file__).resolve().parents[1] / "crossfit-dof" / "rule.py")
cd = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cd)
HORIZONS, mean_miss, fmt = cd.HORIZONS, cd.mean_miss, cd.fmt
TILTED = 5  # steps 0..4: 0.2 .. 1.0 s


def distances(run: str, data: str, split: str = "test"):
    """(d2 [vehicles, F], jitter [vehicles], scene index of each row in ``data``) of ``run``'s best.ckpt (the
    jitter: ``models.common.history_jitter``, the median |second difference| of a vehicle's history
    positions over the points observed with both neighbours, clipped below at 0.005 m; NaN without one)."""
    m, ds = load_model(f"runs/{run}/checkpoints/best.ckpt").eval(), SceneDataset.load(data)
    idx = ds.indices(split)
    d2, jitter, scene = distances_and_jitter(m, ds, idx)
    return d2, jitter, idx[scene]


def log_factor(j: np.ndarray, c: float, log_ref: float) -> np.ndarray:
    """log of the covariance factor (j / j_ref)^(2 c); 0 where j is NaN."""
    return np.where(np.isnan(j), 0.0, 2 * c * (np.log(np.where(np.isnan(j), 1.0, j)) - log_ref))


def step_nll(v: float, d2: np.ndarray, lf: np.ndarray) -> float:
    """Mean NLL (terms free of v and of the factor left out) with covariance factor exp(lf): the t's dof
    part at d2 / f plus log f (half the log-determinant of the 2x2 covariance times f)."""
    q = d2 * np.exp(-lf)
    return float(np.mean(np.log((v - 2) / v) + (v / 2 + 1) * np.log1p(q / (v - 2)) + lf))


def fit(d2: np.ndarray, j: np.ndarray) -> dict:
    """Per step: dof (all 25, the recipe's refit) and, at steps < TILTED, dof and slope c fitted jointly."""
    log_ref = float(np.mean(np.log(j[~np.isnan(j)])))
    dof, c = fit_dof(d2), np.zeros(d2.shape[1])
    for h in range(TILTED):
        ok = ~np.isnan(d2[:, h])
        x, jj = d2[ok, h], j[ok]
        r = minimize(lambda p, x=x, jj=jj: step_nll(2 + math.exp(np.clip(p[0], *RAW_BOUNDS)), x,
                                                    log_factor(jj, p[1], log_ref)),
                     [math.log(dof[h] - 2), 0.0], method="Nelder-Mead",
                     options={"maxiter": 4000, "xatol": 1e-6, "fatol": 1e-10})
        dof[h], c[h] = 2 + math.exp(np.clip(r.x[0], *RAW_BOUNDS)), r.x[1]
    return {"dof": dof, "c": c, "log_ref": log_ref}


def baseline(d2: np.ndarray) -> dict:
    return {"dof": fit_dof(d2), "c": np.zeros(d2.shape[1]), "log_ref": 0.0}


def tilted(d2: np.ndarray, j: np.ndarray, p: dict) -> tuple[np.ndarray, np.ndarray]:
    """(d2 / f, log f) [vehicles, F] under the fitted factors."""
    lf = np.stack([log_factor(j, c, p["log_ref"]) for c in p["c"]], axis=1)
    return d2 * np.exp(-lf), lf


def pooled(parts) -> tuple[np.ndarray, float]:
    """[(d2, j, params)] -> (coverage [levels, F], mean NLL over every point, as ``step_nll``)."""
    hits, d2s, tot, n = [], [], 0.0, 0
    for d2, j, p in parts:
        q, lf = tilted(d2, j, p)
        r2 = np.stack([gaussian.ellipse_radius2(lv, torch.as_tensor(p["dof"])).numpy() for lv in LEVELS])[:, None]
        hits.append(np.where(np.isnan(q), np.inf, q)[None] <= r2)
        d2s.append(d2)
        pts = int((~np.isnan(d2)).sum())
        tot += (nll_points(q, p["dof"]) + float(np.nanmean(np.where(np.isnan(d2), np.nan, lf)))) * pts
        n += pts
    return share(np.concatenate(hits, axis=1), np.concatenate(d2s)), tot / n


def cells68(cov: np.ndarray) -> str:
    return f"{int((np.abs(cov[LEVELS.index(0.68), HORIZONS] - 0.68) <= 0.05).sum())} of 5 68% cells within 5 points"


def show(p: dict) -> str:
    return (f"dof {' / '.join(f'{v:.2f}' for v in p['dof'][:TILTED])} at 0.2..1 s, slope c "
            f"{' / '.join(f'{v:+.3f}' for v in p['c'][:TILTED])}, j_ref {math.exp(p['log_ref']):.4f} m")


def site(path: str) -> list:
    return [distances(f"rtg-s{s}", path)[:2] for s in (0, 1)]


def main(record: bool) -> None:
    us = [distances(f"cf4-{k}", f"runs/g-us101-f4-{k}.npz") for k in range(4)]
    mm = [distances(f"mf2-{k}", f"runs/mf/g-merge-f2-{k}.npz") for k in range(2)]
    mm_d2, mm_j = np.concatenate([m[0] for m in mm]), np.concatenate([m[1] for m in mm])
    us_j = np.concatenate([u[1] for u in us])
    print(f"pool: US-101 {len(us_j)} vehicles (median jitter {np.nanmedian(us_j):.4f} m), "
          f"MONA-Merge held-out {len(mm_d2)} (median {np.nanmedian(mm_j):.4f} m, {int(np.isnan(mm_j).sum())} without)")

    print("US-101, the 590 cross-fitted windows, nested (fold k fitted on the other folds + MONA-Merge)")
    base, cand = [], []
    for k, (d2, j, _) in enumerate(us):
        fd2 = np.concatenate([u[0] for i, u in enumerate(us) if i != k] + [mm_d2])
        fj = np.concatenate([u[1] for i, u in enumerate(us) if i != k] + [mm_j])
        p = fit(fd2, fj)
        print(f"  fold {k}: {show(p)}")
        base.append((d2, j, baseline(fd2)))
        cand.append((d2, j, p))
    (bc, bn), (cc, cn) = pooled(base), pooled(cand)
    print(f"  refitted dof: {fmt(bc)}; mean miss {mean_miss(bc):.2f}; NLL {bn:.4f}; {cells68(bc)}")
    print(f"  tilted:       {fmt(cc)}; mean miss {mean_miss(cc):.2f}; NLL {cn:.4f}; {cells68(cc)}")
    all_d2 = np.concatenate([u[0] for u in us] + [mm_d2])
    all_j = np.concatenate([u[1] for u in us] + [mm_j])
    p_all, b_all = fit(all_d2, all_j), baseline(all_d2)
    print(f"  fitted on the whole pool: {show(p_all)}")

    print("MONA-East's first 10 files, the recipe's seeds 0 and 1 (runs/rtg-sS)")
    misses, nlls = [], []
    for s, (d2, j) in enumerate(site("runs/g-mona-east-a.npz")):
        (oc, on), (tc, tn) = pooled([(d2, j, b_all)]), pooled([(d2, j, p_all)])
        print(f"  seed {s} refitted dof: {fmt(oc)}; mean miss {mean_miss(oc):.2f}; NLL {on:.4f}; {cells68(oc)}")
        print(f"  seed {s} tilted:       {fmt(tc)}; mean miss {mean_miss(tc):.2f}; NLL {tn:.4f}; {cells68(tc)}")
        misses.append(mean_miss(tc) - mean_miss(oc))
        nlls.append(tn - on)
    cd.decide(bc, bn, cc, cn, misses, nlls)
    if not record:
        return
    print("\nFor the record, after the decision")
    both = [(None, np.column_stack([d2, j]), idx) for d2, j, idx in us]
    out = cd.outside_test_crops(both)
    o_d2, o_j = np.concatenate([out[:, :-1], mm_d2]), np.concatenate([out[:, -1], mm_j])
    p_out, b_out = fit(o_d2, o_j), baseline(o_d2)
    print(f"  fitted on the {len(out)} cross-fitted US-101 vehicles outside the test split's crops + MONA-Merge's "
          f"held-out: {show(p_out)}")
    for name, path, p, b in (("US-101 test split", "runs/g-us101-lf.npz", p_out, b_out),
                             ("MONA-East other 20 files", "runs/g-mona-east-b.npz", p_all, b_all)):
        for s, (d2, j) in enumerate(site(path)):
            (oc, on), (tc, tn) = pooled([(d2, j, b)]), pooled([(d2, j, p)])
            print(f"  {name}, seed {s}: refitted dof {fmt(oc)} (mean miss {mean_miss(oc):.2f}); tilted {fmt(tc)} "
                  f"(mean miss {mean_miss(tc):.2f}; {cells68(tc)}); NLL {tn - on:+.4f}")


if __name__ == "__main__":
    main("--record" in sys.argv[1:])
