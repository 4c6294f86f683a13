"""The recipe's five seeds with its last step (the tails refitted and the jitter tilt): per test set and seed
the 68% / 95% ellipses at 1..5 s, NLL, means and best of 5, and over the seeds mean +- sd. Seeds 0 and 1 from
docs/results/jitter-tilt/eval.sh's reports, seeds 2-4 from eval.sh's beside this file. With --learned the
same seeds with their learned tails (best.ckpt), from eval-learned.sh's reports. Run from the repository
root (output: summary.txt, summary-learned.txt)."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TILT = HERE.parent / "jitter-tilt"
SETS = (("US-101 test split (fitted without its traffic, --not-on)", "cal-us101", r"tilt-not-us101-test-s(\d)"),
        ("MONA-East, all 30 files", "cal-mona", r"rtg-s(\d), calibrated"),
        ("MONA-East, its 20 files no rule was decided on", "cal-mona-b", r"rtg-s(\d), calibrated"))
LEARNED_SETS = (("US-101 test split", "learned-us101"), ("MONA-East, all 30 files", "learned-mona"),
                ("MONA-East, its 20 files no rule was decided on", "learned-mona-b"))
CV = ("cal-us101", "cal-mona", "cal-mona-b")  # the jitter tilt's reports of each set, which hold the CVs too


def seeds(report: str, pattern: str, paths=None) -> dict[int, dict]:
    out = {}
    for path in paths or (TILT / f"{report}.json", HERE / f"{report}.json"):
        for name, r in json.loads(path.read_text())["results"].items():
            m = re.search(pattern, name)
            if m:
                out[int(m.group(1))] = r
    return dict(sorted(out.items()))


def cells(x) -> str:
    return " / ".join(f"{v:.1f}" for v in x)


def main(learned: bool) -> None:
    sets = ([(t, None, r"\(rtg-s(\d)\)$", (HERE / f"{r}.json",)) for t, r in LEARNED_SETS]
            if learned else [(t, r, p, None) for t, r, p in SETS])
    for (title, report, pattern, paths), cv_report in zip(sets, CV):
        rs = seeds(report, pattern, paths)
        c68 = np.array([r["mean"]["coverage"]["0.68"] for r in rs.values()]) * 100
        c95 = np.array([r["mean"]["coverage"]["0.95"] for r in rs.values()]) * 100
        print(f"{title}: seeds {', '.join(map(str, rs))}")
        for (s, r), a, b in zip(rs.items(), c68, c95):
            within = int((np.abs(a - 68) <= 5).sum())
            print(f"  seed {s}: 68% {cells(a)} ({within} of 5 within 5 points); 95% {cells(b)}; NLL "
                  f"{r['mean']['nll']:.3f}; means {r['mean']['rmse_avg']:.3f} m"
                  + (f", best of 5 {r['best_of_5']['rmse_avg']:.3f} m" if "best_of_5" in r else ""))
        m = np.array([r["mean"]["rmse_avg"] for r in rs.values()])
        cv = json.loads((TILT / f"{cv_report}.json").read_text())["results"]["CV (last 2 points)"]["mean"]["rmse_avg"]
        bo5 = [r["best_of_5"]["rmse_avg"] for r in rs.values() if "best_of_5" in r]
        best = f", best of 5 {np.mean(bo5):.3f} +- {np.std(bo5, ddof=1):.3f} m" if len(bo5) > 1 else ""
        print(f"  means over the seeds {m.mean():.3f} +- {m.std(ddof=1):.3f} m ({m.mean() / cv:.2f}x the two-point CV, "
              f"{cv:.3f} m){best}")
        print(f"  over the seeds: 68% {cells(c68.mean(0))} (sd {cells(c68.std(0, ddof=1))}); 95% "
              f"{cells(c95.mean(0))}; 68% cells within 5 points {int((np.abs(c68 - 68) <= 5).sum())} of "
              f"{c68.size}; seeds with every 68% cell within {int((np.abs(c68 - 68) <= 5).all(1).sum())} of "
              f"{len(c68)}")


if __name__ == "__main__":
    main("--learned" in sys.argv[1:])
