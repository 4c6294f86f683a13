"""The rule of prereg.md beside this file: the recipe's per-step Student-t dof refitted on the cross-fitted
US-101 windows. Run from the repository root after docs/results/cross-fitted/ (its fold runs runs/cf4-k and
fold files runs/g-us101-f4-k.npz) and the recipe's runs/rtg-s0, -s1:

    python docs/results/crossfit-dof/rule.py [--record]

prints the decision's four checks; with --record also the test sets (after the decision). Uses the
calibration functions of `gstcn calibrate` (training/calibrate.py): squared Mahalanobis distances of the true
positions, the per-step maximum-likelihood dof, coverage and the dof-dependent part of the NLL."""
from __future__ import annotations

import sys

import numpy as np

from gstcn import gaussian
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
from gstcn.training.calibrate import LEVELS, fit_dof, inside, nll_points, share, squared_distances

FOLDS = 4
HORIZONS = [4, 9, 14, 19, 24]  # steps of 1..5 s at 5 Hz


def mean_miss(cov: np.ndarray) -> float:
    """Mean |coverage - nominal| in points over the levels and the horizons (cov [levels, F])."""
    c = cov[:, HORIZONS]
    return float(np.abs(c - np.array(LEVELS)[:, None]).mean() * 100)


def fmt(cov: np.ndarray) -> str:
    return "; ".join(f"{int(p * 100)}% " + " / ".join(f"{100 * v:.1f}" for v in cov[i, HORIZONS])
                     for i, p in enumerate(LEVELS))


def pooled(parts):
    """[(d2, dof)] -> (coverage [levels, F], mean dof-dependent NLL) pooled over every point of the parts."""
    hits = np.concatenate([inside(d2, dof) for d2, dof in parts], axis=1)
    d2s = np.concatenate([d2 for d2, _ in parts])
    pts = [int((~np.isnan(d2)).sum()) for d2, _ in parts]
    nll = sum(nll_points(d2, dof) * n for (d2, dof), n in zip(parts, pts)) / sum(pts)
    return share(hits, d2s), nll


def decide(own_cov, own_nll, cand_cov, cand_nll, misses, nlls) -> bool:
    """Prints the four checks (US-101's mean miss and NLL; MONA-East's seeds' mean changes ``misses`` and
    ``nlls``) and the decision."""
    c1, c2 = mean_miss(cand_cov) < mean_miss(own_cov), cand_nll <= own_nll
    c3, c4 = float(np.mean(misses)) <= 0.5, float(np.mean(nlls)) <= 0.01
    print(f"check 1 (US-101 mean miss smaller): {'held' if c1 else 'FAILED'} "
          f"({mean_miss(own_cov):.2f} -> {mean_miss(cand_cov):.2f})")
    print(f"check 2 (US-101 NLL not higher): {'held' if c2 else 'FAILED'} ({cand_nll - own_nll:+.4f})")
    print(f"check 3 (MONA-East mean miss at most +0.5): {'held' if c3 else 'FAILED'} ({np.mean(misses):+.2f})")
    print(f"check 4 (MONA-East NLL at most +0.01): {'held' if c4 else 'FAILED'} ({np.mean(nlls):+.4f})")
    print("decision:", "ACCEPTED" if c1 and c2 and c3 and c4 else "REJECTED")
    return c1 and c2 and c3 and c4


def us101_folds() -> list:
    """Per fold k: (run cf4-k's own dof, d2 of its fold's test windows, those windows' scene indices)."""
    folds = []
    for k in range(FOLDS):
        m = load_model(f"runs/cf4-{k}/checkpoints/best.ckpt").eval()
        ds = SceneDataset.load(f"runs/g-us101-f4-{k}.npz")
        idx = ds.indices("test")
        d2, row_scene = squared_distances(m, ds, idx)
        folds.append((gaussian.fixed_dof(m).numpy(), d2, idx[row_scene]))
    return folds


def site(path, split="test") -> list:
    """(d2, own dof) of the recipe's seeds 0 and 1 (runs/rtg-sS) on ``split`` of ``path``."""
    ds = SceneDataset.load(path)
    rows = []
    for s in (0, 1):
        m = load_model(f"runs/rtg-s{s}/checkpoints/best.ckpt").eval()
        d2, _ = squared_distances(m, ds, ds.indices(split))
        rows.append((d2, gaussian.fixed_dof(m).numpy()))
    return rows


def outside_test_crops(folds) -> np.ndarray:
    """The d2 rows of ``us101_folds()`` whose crops are outside the recipe's own test split (its recording
    groups), after checking that every fold file has the crops' windows and that the folds partition them."""
    from gstcn.evaluation.crossfit import _same_windows

    us = SceneDataset.load("runs/g-us101-lf.npz")  # the recipe's own split: its test windows' crops
    for k in range(FOLDS):
        assert _same_windows(us, SceneDataset.load(f"runs/g-us101-f4-{k}.npz")), f"fold {k}'s windows differ"
    scored = np.concatenate([np.unique(f[2]) for f in folds])
    assert len(scored) == len(np.unique(scored)) == len(us), "the folds' test windows do not partition the crops"
    g, _ = us.recording_groups()
    test_groups = set(g[us.sc_rec[us.indices("test")]].tolist())
    return np.concatenate([f[1][~np.isin(g[us.sc_rec[f[2]]], list(test_groups))] for f in folds])


def main(record: bool) -> None:
    folds = us101_folds()
    print("US-101, the 590 cross-fitted windows (each fold's windows by the model that did not train on them)")
    own_cov, own_nll = pooled([(d2, dof) for dof, d2, _ in folds])
    nested = []
    for k, (_, d2, _) in enumerate(folds):
        fitted = fit_dof(np.concatenate([f[1] for j, f in enumerate(folds) if j != k]))
        print(f"  fold {k}: own dof {' / '.join(f'{v:.2f}' for v in folds[k][0][HORIZONS])}, fitted on the "
              f"other folds {' / '.join(f'{v:.2f}' for v in fitted[HORIZONS])}")
        nested.append((d2, fitted))
    cand_cov, cand_nll = pooled(nested)
    print(f"  own dof:    {fmt(own_cov)}; mean miss {mean_miss(own_cov):.2f}; NLL (dof part) {own_nll:.4f}")
    print(f"  refitted:   {fmt(cand_cov)}; mean miss {mean_miss(cand_cov):.2f}; NLL (dof part) {cand_nll:.4f}")
    all_d2 = np.concatenate([f[1] for f in folds])
    dof_all = fit_dof(all_d2)
    print(f"  dof fitted on all 590 windows: {' / '.join(f'{v:.2f}' for v in dof_all[HORIZONS])}")

    print("MONA-East's first 10 files, the recipe's seeds 0 and 1 (runs/rtg-sS)")
    misses, nlls = [], []
    for s, (d2, own) in enumerate(site("runs/g-mona-east-a.npz")):
        (co, no), (cc, nc) = pooled([(d2, own)]), pooled([(d2, dof_all)])
        print(f"  seed {s} own:      {fmt(co)}; mean miss {mean_miss(co):.2f}; NLL (dof part) {no:.4f}")
        print(f"  seed {s} refitted: {fmt(cc)}; mean miss {mean_miss(cc):.2f}; NLL (dof part) {nc:.4f}")
        misses.append(mean_miss(cc) - mean_miss(co))
        nlls.append(nc - no)
    decide(own_cov, own_nll, cand_cov, cand_nll, misses, nlls)
    if not record:
        return
    print("\nFor the record, after the decision")
    outside = outside_test_crops(folds)
    dof_out = fit_dof(outside)
    print(f"  dof fitted on the {len(outside)} cross-fitted vehicles outside the test split's crops: "
          f"{' / '.join(f'{v:.2f}' for v in dof_out[HORIZONS])}")
    for name, path, dof in (("US-101 test split", "runs/g-us101-lf.npz", dof_out),
                            ("MONA-East other 20 files", "runs/g-mona-east-b.npz", dof_all)):
        for s, (d2, own) in enumerate(site(path)):
            (co, no), (cc, nc) = pooled([(d2, own)]), pooled([(d2, dof)])
            print(f"  {name}, seed {s}: own {fmt(co)} (mean miss {mean_miss(co):.2f}); refitted {fmt(cc)} "
                  f"(mean miss {mean_miss(cc):.2f}); NLL {nc - no:+.4f}")


if __name__ == "__main__":
    main("--record" in sys.argv[1:])
