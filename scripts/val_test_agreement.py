"""Does the validation split rank training runs as the test sets do? For every run RUN with
runs/RUN/config.json, its Lightning metrics and the evaluations RUN-eval.json (a test split) and
RUN-on-mona.json (a second, unseen site), the last epoch's validation RMSE against both test RMSEs
(GSTCN's means, average over 1..5 s): Pearson and Spearman correlations with their p-values.

    python scripts/val_test_agreement.py [RUNS_DIR] [--epochs 20] [--data us101-lf.npz] [--extra partial.npz]

Only runs with that epoch count, data file and extra data are compared (one family of runs)."""
import argparse
import csv
import json
from pathlib import Path

import numpy as np
from scipy.stats import pearsonr, spearmanr


def gstcn_avg(path: Path) -> float:
    res = json.loads(path.read_text())["results"]
    return res[next(k for k in res if k.startswith("GSTCN"))]["mean"]["rmse_avg"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="?", default="runs")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--data", default="us101-lf.npz")
    ap.add_argument("--extra", default="partial.npz")
    a = ap.parse_args()
    rows = []
    for cfg_path in sorted(Path(a.runs).glob("*/config.json")):
        run = cfg_path.parent
        test, mona = run.parent / f"{run.name}-eval.json", run.parent / f"{run.name}-on-mona.json"
        metrics = run / "logs" / "version_0" / "metrics.csv"
        if not (test.exists() and mona.exists() and metrics.exists()):
            continue
        cfg = json.loads(cfg_path.read_text())
        extra = [Path(p).name for p in cfg["train"].get("extra_data", [])]
        same = (cfg.get("arch"), cfg["train"]["epochs"], Path(cfg["data"]).name, extra) == (
            "gstcn", a.epochs, a.data, [a.extra])
        if not same:
            continue
        val = [r for r in csv.DictReader(metrics.open()) if r.get("val_rmse_avg")]
        if not val:
            continue
        rows.append((run.name, float(val[-1]["val_rmse_avg"]), gstcn_avg(test), gstcn_avg(mona)))
    if len(rows) < 3:
        raise SystemExit(f"{len(rows)} runs of this family in {a.runs}: too few to correlate")
    for r in rows:
        print(f"{r[0]:24s} validation {r[1]:.3f}  test {r[2]:.3f}  second site {r[3]:.3f}")
    v = np.array([r[1:] for r in rows])
    print(f"{len(rows)} runs")
    for name, i, j in (("validation - test", 0, 1), ("validation - second site", 0, 2), ("test - second site", 1, 2)):
        p, s = pearsonr(v[:, i], v[:, j]), spearmanr(v[:, i], v[:, j])
        print(f"{name:26s} Pearson {p[0]:+.2f} (p {p[1]:.3f})  Spearman {s[0]:+.2f} (p {s[1]:.3f})")


if __name__ == "__main__":
    main()
