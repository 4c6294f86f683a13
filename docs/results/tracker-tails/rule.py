"""The rule of prereg.md beside this file: the recipe's per-step Student-t dof refitted on the pooled held-out
windows of both real trackers it trains on (the 590 cross-fitted US-101 windows of runs/cf4-k and MONA-Merge's
two held-out folds of runs/mf2-k). Run from the repository root after docs/results/cross-fitted/, the fold runs
of prereg.md and the recipe's runs/rtg-s0, -s1:

    python docs/results/tracker-tails/rule.py [--record]

prints the decision's four checks; with --record also the test sets (after the decision). The checks and
their helpers are crossfit-dof's (docs/results/crossfit-dof/rule.py), the dof fitted on more windows."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from gstcn import gaussian
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
from gstcn.training.calibrate import LEVELS, fit_dof, squared_distances

_spec = importlib.util.spec_from_file_location(
    "crossfit_dof_rule", Path(__file__).resolve().parents[1] / "crossfit-dof" / "rule.py")
cd = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cd)
HORIZONS, mean_miss, fmt, pooled, site = cd.HORIZONS, cd.mean_miss, cd.fmt, cd.pooled, cd.site


def dofs(v: np.ndarray) -> str:
    return " / ".join(f"{x:.2f}" for x in v[HORIZONS])


def cells68(cov: np.ndarray) -> str:
    """How many of the 68% cells at 1..5 s are within 5 points of nominal."""
    return f"{int((np.abs(cov[LEVELS.index(0.68), HORIZONS] - 0.68) <= 0.05).sum())} of 5 68% cells within 5 points"


def main(record: bool) -> None:
    us = cd.us101_folds()  # (own dof, d2, scene index in the full crops file) per US-101 fold
    merge = []
    for k in range(2):
        m = load_model(f"runs/mf2-{k}/checkpoints/best.ckpt").eval()
        ds = SceneDataset.load(f"runs/mf/g-merge-f2-{k}.npz")
        tr = SceneDataset.load(f"runs/mf/g-merge-f2-{k}-train.npz")
        train_vids = set(tr.vehicle_ids(tr.indices(None)).tolist())
        idx = ds.indices("test")
        # the fold run's MONA-Merge scenes are this file's train split, so its test split was never trained on
        assert len(tr) == int((ds.split == 0).sum()) and len(idx) and (ds.split[idx] == 2).all()
        d2, _ = squared_distances(m, ds, idx)
        merge.append(d2)
        shared = len(set(ds.vehicle_ids(idx).tolist()) & train_vids)
        print(f"MONA-Merge fold {k}: {len(idx)} held-out scenes, {len(d2)} vehicles, points at 1..5 s "
              f"{' / '.join(str(int((~np.isnan(d2[:, h])).sum())) for h in HORIZONS)}; {shared} of its vehicles "
              "also in the fold's training scenes (other moments)")
    merge_d2 = np.concatenate(merge)
    own_m, _ = pooled([(merge[k], gaussian.fixed_dof(load_model(f"runs/mf2-{k}/checkpoints/best.ckpt")).numpy())
                       for k in range(2)])
    print(f"  MONA-Merge held-out with its fold runs' own dof: {fmt(own_m)}")
    print(f"  dof fitted on MONA-Merge's held-out windows alone: {dofs(fit_dof(merge_d2))} (not the candidate)")

    print("US-101, the 590 cross-fitted windows, nested (fold k with dof fitted on the other folds + MONA-Merge)")
    own_cov, own_nll = pooled([(d2, dof) for dof, d2, _ in us])
    nested = []
    for k, (own, d2, _) in enumerate(us):
        fitted = fit_dof(np.concatenate([f[1] for j, f in enumerate(us) if j != k] + [merge_d2]))
        print(f"  fold {k}: own dof {dofs(own)}, fitted {dofs(fitted)}")
        nested.append((d2, fitted))
    cand_cov, cand_nll = pooled(nested)
    print(f"  own dof:    {fmt(own_cov)}; mean miss {mean_miss(own_cov):.2f}; NLL (dof part) {own_nll:.4f}; "
          f"{cells68(own_cov)}")
    print(f"  refitted:   {fmt(cand_cov)}; mean miss {mean_miss(cand_cov):.2f}; NLL (dof part) {cand_nll:.4f}; "
          f"{cells68(cand_cov)}")
    us_all = np.concatenate([f[1] for f in us])
    dof_all = fit_dof(np.concatenate([us_all, merge_d2]))
    print(f"  dof fitted on all 590 US-101 windows + MONA-Merge's held-out: {dofs(dof_all)} "
          f"(US-101 alone: {dofs(fit_dof(us_all))})")

    print("MONA-East's first 10 files, the recipe's seeds 0 and 1 (runs/rtg-sS)")
    misses, nlls = [], []
    for s, (d2, own) in enumerate(site("runs/g-mona-east-a.npz")):
        (co, no), (cc, nc) = pooled([(d2, own)]), pooled([(d2, dof_all)])
        print(f"  seed {s} own:      {fmt(co)}; mean miss {mean_miss(co):.2f}; NLL (dof part) {no:.4f}; {cells68(co)}")
        print(f"  seed {s} refitted: {fmt(cc)}; mean miss {mean_miss(cc):.2f}; NLL (dof part) {nc:.4f}; {cells68(cc)}")
        misses.append(mean_miss(cc) - mean_miss(co))
        nlls.append(nc - no)
    cd.decide(own_cov, own_nll, cand_cov, cand_nll, misses, nlls)
    if not record:
        return
    print("\nFor the record, after the decision")
    outside = cd.outside_test_crops(us)
    dof_out = fit_dof(np.concatenate([outside, merge_d2]))
    print(f"  dof fitted on the {len(outside)} cross-fitted US-101 vehicles outside the test split's crops + "
          f"MONA-Merge's held-out: {dofs(dof_out)}")
    for name, path, dof in (("US-101 test split", "runs/g-us101-lf.npz", dof_out),
                            ("MONA-East other 20 files", "runs/g-mona-east-b.npz", dof_all)):
        for s, (d2, own) in enumerate(site(path)):
            (co, no), (cc, nc) = pooled([(d2, own)]), pooled([(d2, dof)])
            print(f"  {name}, seed {s}: own {fmt(co)} (mean miss {mean_miss(co):.2f}); refitted {fmt(cc)} "
                  f"(mean miss {mean_miss(cc):.2f}; {cells68(cc)}); NLL {nc - no:+.4f}")


if __name__ == "__main__":
    main("--record" in sys.argv[1:])
