"""The recipe's five seeds on the geometry-prepared test sets (five-seeds.txt): mean +- sd of the means and
best of 5, the ratio to the two-point CV, the calibration ranges. Reads the `gstcn evaluate` reports of
eval-geometry-record.sh (seeds 0, 1), eval-seeds-2-4.sh, eval-baselines-g.sh (for CV) and eval-mona-b.sh,
run from the repository root."""
import json

import numpy as np


def gstcn_rows(path):
    return [(r["mean"], r.get("best_of_5", {})) for n, r in json.load(open(path))["results"].items() if "GSTCN" in n]


def seeds(tag):
    """The five seeds' reports on one test set (seeds 0 and 1 in one report, then 2, 3, 4)."""
    return [f"runs/rtg{s}-{tag}.json" for s in ("", "2", "3", "4")]


def main() -> None:
    for site, reports, cv_report in (("US-101 test split", seeds("us101"), "runs/base-on-g-us101.json"),
                                     ("MONA-East (all)", seeds("mona"), "runs/base-on-g-mona.json"),
                                     # the 20 files no rule read (eval-mona-b.sh: the five seeds and CV in one)
                                     ("MONA-East (other 20 files)", ["runs/rtg5-mona-b.json"],
                                      "runs/rtg5-mona-b.json")):
        rows = sum((gstcn_rows(r) for r in reports), [])
        cv = json.load(open(cv_report))["results"]["CV (last 2 points)"]["mean"]
        m = np.array([a["rmse_avg"] for a, _ in rows])
        b = np.array([bb["rmse_avg"] for _, bb in rows])
        nll = np.array([a["nll"] for a, _ in rows])
        hz = np.array([a["rmse"] for a, _ in rows])
        c68 = np.array([a["coverage"]["0.68"] for a, _ in rows]) * 100
        c95 = np.array([a["coverage"]["0.95"] for a, _ in rows]) * 100
        print(f"{site}: seeds 0-4 means {np.round(m, 3).tolist()} -> {m.mean():.3f} +- {m.std(ddof=1):.3f} m "
              f"({m.mean() / cv['rmse_avg']:.3f}x the two-point CV {cv['rmse_avg']:.4f}); per horizon "
              f"{np.round(hz.mean(0), 2).tolist()}")
        print(f"  best of 5 {np.round(b, 3).tolist()} -> {b.mean():.3f} +- {b.std(ddof=1):.3f}; NLL {nll.mean():.2f}")
        print(f"  68% ellipses per seed (1..5 s): {[np.round(x, 1).tolist() for x in c68]}; range "
              f"{c68.min():.1f}-{c68.max():.1f}")
        print(f"  95% ellipses range {c95.min():.1f}-{c95.max():.1f}")
        print(f"  below the two-point CV at every horizon for every seed: {bool((hz < np.array(cv['rmse'])).all())}")


if __name__ == "__main__":
    main()
