"""The metrics of trained models on the --extra-val validation split (--data's val scenes and the extra
dataset's unseen val blocks, as ``gstcn train --extra-val`` builds it): RMSE at 1..5 s and its average,
the NLL of each model's own predictive distribution (Gaussian or Student-t) and the 68% / 95% ellipse
coverage at 1..5 s, with the largest miss from nominal. For choosing between settings on validation
(calibration included) rather than on a test split.

    python scripts/extra_val_metrics.py CHECKPOINT [CHECKPOINT ...] [--data runs/us101-lf.npz]
        [--extra runs/partial.npz] [--json OUT.json]"""
import argparse
import json

import numpy as np
import torch

from gstcn.data.scenes import SceneDataset
from gstcn.evaluation.evaluate import evaluate_predictor
from gstcn.models.checkpoint import load_model
from gstcn.training.train import with_extra_data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--data", default="runs/us101-lf.npz")
    ap.add_argument("--extra", default="runs/partial.npz")
    ap.add_argument("--json", default="")
    a = ap.parse_args()
    torch.manual_seed(0)
    joined, _ = with_extra_data(SceneDataset.load(a.data), [a.extra], extra_val=True)
    idx = joined.indices("val")
    out = {}
    for ck in a.checkpoints:
        m = evaluate_predictor(load_model(ck), joined, idx, k=0)["mean"]
        cov = {lvl: [round(100 * v, 1) for v in m["coverage"][lvl]] for lvl in ("0.68", "0.95")}
        miss = max(abs(v - 100 * float(lvl)) for lvl, vs in cov.items() for v in vs)
        out[ck] = {"rmse": [round(v, 3) for v in m["rmse"]], "rmse_avg": round(m["rmse_avg"], 4),
                   "nll": round(m["nll"], 4), "coverage": cov, "largest_miss_points": round(miss, 1),
                   "dof": np.round(np.asarray(m.get("dof", [])), 2).tolist()}  # a pair per step with axes
        print(f"{ck}: {len(idx)} validation scenes, RMSE {out[ck]['rmse']} avg {out[ck]['rmse_avg']}, "
              f"NLL {out[ck]['nll']}, 68% {cov['0.68']}, 95% {cov['0.95']}, largest miss {miss:.1f} points"
              + (f", dof {out[ck]['dof']}" if out[ck]["dof"] else ""))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
