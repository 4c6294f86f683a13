"""The centre vehicle's errors and ellipse coverage with its neighbours and alone (every other vehicle
removed from the scene): does a model's use of its neighbours narrow its ellipses more than its errors?

    python scripts/centre_alone_coverage.py DATA.npz CHECKPOINT[,CHECKPOINT ...] [--split test]

Prints, per checkpoint, the centre vehicle's RMSE at 1..5 s and the fraction of its true positions inside
the predicted 68% and 95% ellipses, for the scenes as they are and for the centre vehicle alone."""
import argparse

import numpy as np
import torch

from gstcn.data.scenes import SceneDataset
from gstcn.evaluation.evaluate import evaluate_predictor
from gstcn.models.checkpoint import load_model


def centre_alone(g: dict) -> dict:
    """The gathered scenes with every vehicle but the centre one removed."""
    g = dict(g)
    b, n = g["veh_mask"].shape
    keep = np.zeros((b, n), bool)
    keep[np.arange(b), g["centre"]] = True
    g["veh_mask"] = g["veh_mask"] & keep
    for k in ("hist_mask", "fut_mask"):
        g[k] = g[k] & keep[..., None]
    for k in ("hist", "fut"):
        g[k] = np.where(keep[..., None, None], g[k], np.nan)
    return g


def centre_group(b) -> dict:
    m = torch.zeros_like(b.veh_mask)
    m[torch.arange(m.shape[0]), b.centre] = True
    return {"centre": m & b.veh_mask}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("checkpoints", help="comma-separated")
    ap.add_argument("--split", default="test")
    a = ap.parse_args()
    ds = SceneDataset.load(a.data)
    idx = ds.indices(a.split)
    for ck in a.checkpoints.split(","):
        m = load_model(ck)
        full = evaluate_predictor(m, ds, idx, k=0, groups=centre_group)["groups"]["centre"]
        alone = evaluate_predictor(m, ds, idx, k=0, transform=centre_alone)["mean"]
        for name, r in (("with its neighbours", full), ("alone", alone)):
            c = {lvl: [round(100 * v, 1) for v in r["coverage"][lvl]] for lvl in ("0.68", "0.95")}
            print(f"{ck} on {a.data} ({a.split}, {len(idx)} centre vehicles), {name}: RMSE "
                  f"{[round(v, 2) for v in r['rmse_centre']]} m, 68% {c['0.68']}, 95% {c['0.95']}", flush=True)


if __name__ == "__main__":
    main()
