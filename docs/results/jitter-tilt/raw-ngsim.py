"""A check of the jitter tilt on a third processing of NGSIM's tracker, looked at after its decision and not put
to a rule: the raw NGSIM US-101 rows (runs/partial.npz, ../shared/data/ngsim-us101-partial: not smoothed,
10 Hz read at 5 Hz), whose histories jitter less than the CommonRoad US-101 crops' (median 0.025 m over all
their vehicles against 0.047 m), though the tracker is the same. A user's own NGSIM files are of this kind.

Each fold run of the recipe (runs/cf4-k) dropped from its training the partial scenes holding a vehicle id of
its fold's validation or test crops (``train.with_extra_data``); those scenes' rows of those vehicles are scored
here with fold k's model, calibrated as the recipe does but nested (dof and tilt fitted without fold k's
windows: the other three folds plus MONA-Merge's held-out halves, ``rule.py``'s ``fit``), against the learned
dof and the dof refitted alone. For comparison, 1,000 partial scenes each fold run did train on, with its
learned dof. The same vehicles' CommonRoad windows at other moments can be in a fold run's training, so these
rows are held out only in the sense above. Run from the repository root (10 s; output: raw-ngsim.txt):

    python docs/results/jitter-tilt/raw-ngsim.py"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import torch

from gstcn import gaussian
from gstcn.data.batching import scene_loader
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
from gstcn.models.common import history_jitter

_spec = importlib.util.spec_from_file_location("jitter_tilt_rule", Path(__file__).resolve().parent / "rule.py")
jt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(jt)


def vehicle_rows(model, ds: SceneDataset, idx, vids) -> tuple[np.ndarray, np.ndarray]:
    """(d2 [rows, F], jitter [rows]) of the vehicles of scenes ``idx`` whose id is in ``vids``."""
    d2s, jits = [], []
    for b in scene_loader(ds, idx, 128):
        with torch.no_grad():
            d2 = gaussian.mahalanobis2(model(*b.inputs).double(), b.fut.double())
        d2 = torch.where(b.fut_mask, d2, torch.full_like(d2, float("nan"))).numpy()
        track = b.track.numpy()
        vid = np.where(track >= 0, ds.trk_vid[np.maximum(track, 0)], -1)
        keep = b.veh_mask.numpy() & np.isin(vid, vids)
        d2s.append(d2[keep])
        jits.append(history_jitter(b.hist, b.hist_mask).double().numpy()[keep])
    return np.concatenate(d2s), np.concatenate(jits)


def learned(model, width: int) -> dict:
    return {"dof": gaussian.fixed_dof(model).numpy().astype(float), "c": np.zeros(width), "log_ref": 0.0}


def median_jitter(ds: SceneDataset) -> float:
    """Over every vehicle of every scene (as the pools count them)."""
    j = [history_jitter(b.hist, b.hist_mask).numpy()[b.veh_mask.numpy()] for b in scene_loader(ds, range(len(ds)), 256)]
    return float(np.nanmedian(np.concatenate(j)))


def main() -> None:
    part = SceneDataset.load("runs/partial.npz")
    print(f"median history jitter over every scene's vehicles: raw rows (runs/partial.npz) "
          f"{median_jitter(part):.4f} m, CommonRoad crops (runs/g-us101-lf.npz) "
          f"{median_jitter(SceneDataset.load('runs/g-us101-lf.npz')):.4f} m")
    us = [jt.distances(f"cf4-{k}", f"runs/g-us101-f4-{k}.npz") for k in range(4)]
    mm = [jt.distances(f"mf2-{k}", f"runs/mf/g-merge-f2-{k}.npz") for k in range(2)]
    rng = np.random.default_rng(0)
    parts = {"learned dof": [], "refitted dof": [], "refitted dof + tilt": [], "trained-on rows, learned dof": []}
    for k in range(4):
        ds = SceneDataset.load(f"runs/g-us101-f4-{k}.npz")
        held = ds.vehicle_ids(np.r_[ds.indices("val"), ds.indices("test")])
        dropped = part.scenes_with_vehicles(held) & (part.split >= 0)
        m = load_model(f"runs/cf4-{k}/checkpoints/best.ckpt").eval()
        d2, j = vehicle_rows(m, part, np.flatnonzero(dropped), held)
        pool = [u for i, u in enumerate(us) if i != k] + mm
        fd2, fj = np.concatenate([p[0] for p in pool]), np.concatenate([p[1] for p in pool])
        parts["learned dof"].append((d2, j, learned(m, d2.shape[1])))
        parts["refitted dof"].append((d2, j, jt.baseline(fd2)))
        parts["refitted dof + tilt"].append((d2, j, jt.fit(fd2, fj)))
        seen = rng.choice(np.flatnonzero(~dropped & (part.split >= 0)), 1000, replace=False)
        sd2, sj = vehicle_rows(m, part, seen, part.vehicle_ids(seen))
        parts["trained-on rows, learned dof"].append((sd2, sj, learned(m, sd2.shape[1])))
        print(f"fold {k}: {int(dropped.sum())} partial scenes dropped from its training, {len(d2)} rows of its "
              f"held vehicles (median jitter {np.nanmedian(j):.4f} m); {len(sd2)} rows of 1,000 trained-on scenes "
              f"(median {np.nanmedian(sj):.4f} m)")
    for name, p in parts.items():
        cov, nll = jt.pooled(p)
        print(f"{name:29s} {jt.fmt(cov)}; mean miss {jt.mean_miss(cov):.2f}; NLL {nll:.4f}")


if __name__ == "__main__":
    main()
