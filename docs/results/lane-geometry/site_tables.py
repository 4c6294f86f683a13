"""One table per test set of today's default data (lanes numbered by geometry): every model trained under the
recipe, per horizon, from the `gstcn evaluate` reports copied into docs/results (site-tables.md; the README's
"Results on real scenes never seen in training" quotes it).

    python docs/results/lane-geometry/site_tables.py > docs/results/lane-geometry/site-tables.md

A model with several seeds gets the mean of its seeds per horizon (GSTCN: mean +- sd over its five seeds),
its seeds' averages listed; calibration is the share of true positions inside the 68% ellipse per horizon,
the mean over seeds, and the range of the 95% ellipse's share over seeds and horizons. Run from the
repository root."""
import json
import re
from pathlib import Path

import numpy as np

G, B = Path("docs/results/lane-geometry"), Path("docs/results/baselines-geometry")
SETS = {
    "US-101 test split (205 scenes)": [G / "rtg-us101.json", G / "rtg2-us101.json", G / "rtg3-us101.json",
                                       G / "rtg4-us101.json", B / "rtgb-us101.json", B / "rtgb-vlstm-us101.json",
                                       B / "rtgb-cslstm-m-s1-us101.json", B / "rtgb-cslstm-s1-us101.json"],
    "MONA-East, all 30 files (11,212 scenes)": [
        G / "rtg-mona.json", G / "rtg2-mona.json", G / "rtg3-mona.json", G / "rtg4-mona.json", B / "rtgb-mona.json",
        B / "rtgb-vlstm-mona.json", B / "rtgb-cslstm-m-s1-mona.json", B / "rtgb-cslstm-s1-mona.json"],
    "MONA-East, its other 20 files (6,902 scenes; no rule was decided on them)": [
        G / "rtg5-mona-b.json", B / "rtgb-all-mona-b.json", B / "rtgb-cslstm-s1-mona-b.json"],
}
ORDER = ["GSTCN", "CS-LSTM-M (mixture)", "CS-LSTM-M", "CS-LSTM", "V-LSTM", "CV (Kalman)", "CV (last 2 points)"]


def family(name: str) -> str:
    """'CS-LSTM-M (rtgb-cslstm-m) (mixture)' -> 'CS-LSTM-M (mixture)': the model without its run's name (the
    CV baselines' names are theirs whole)."""
    return name if name.startswith("CV") else re.sub(r" \((?!mixture\))[^)]*\)", "", name)


def collect(paths) -> dict[str, list[dict]]:
    """{model family: its results, one per seed}; CV once (every report of a set scores the same scenes)."""
    out: dict[str, list[dict]] = {}
    scenes = set()
    for p in paths:
        rep = json.loads(p.read_text())
        scenes.add(rep["scenes"])
        for name, res in rep["results"].items():
            fam = family(name)
            if fam.startswith("CV") and fam in out:
                continue
            out.setdefault(fam, []).append(res)
    if len(scenes) != 1:
        raise SystemExit(f"the reports of one set score different scene counts: {sorted(scenes)}")
    return out


def fmt(a: np.ndarray, sd: bool) -> list[str]:
    m = a.mean(0)
    if not sd:
        return [f"{v:.2f}" for v in m]
    s = a.std(0, ddof=1)
    return [f"{v:.2f} ± {e:.2f}" for v, e in zip(m, s)]


def row(fam: str, results: list[dict]) -> str:
    mean = [r["mean"] for r in results]
    hz = np.array([m["rmse"] for m in mean])
    avg = np.array([m["rmse_avg"] for m in mean])
    five = len(results) >= 3
    avg_cell = f"**{avg.mean():.3f} ± {avg.std(ddof=1):.3f}**" if five else " / ".join(f"{v:.3f}" for v in avg)
    bo5 = [r["best_of_5"]["rmse_avg"] for r in results if "best_of_5" in r]
    bo5_cell = (f"{np.mean(bo5):.3f} ± {np.std(bo5, ddof=1):.3f}" if five else " / ".join(f"{v:.3f}" for v in bo5))
    nll = np.mean([m["nll"] for m in mean])
    c68 = np.array([m["coverage"]["0.68"] for m in mean]) * 100
    c95 = np.array([m["coverage"]["0.95"] for m in mean]) * 100
    seeds = f"{len(results)}" if not fam.startswith("CV") else "-"
    return (f"| {fam} | {seeds} | " + " | ".join(fmt(hz, five)) + f" | {avg_cell} | {bo5_cell} | {nll:.2f} | "
            + " / ".join(f"{v:.0f}" for v in c68.mean(0)) + f"% | {c95.min():.0f}-{c95.max():.0f}% |")


def main() -> None:
    for title, paths in SETS.items():
        models = collect(paths)
        print(f"**{title}**, all vehicles, RMSE of the means in metres\n")
        print("| model | seeds | 1 s | 2 s | 3 s | 4 s | 5 s | avg | best of 5 avg | NLL "
              "| 68% ellipse holds (1..5 s) | 95% ellipse holds |")
        print("|---" * 12 + "|")
        for fam in ORDER:
            if fam in models:
                print(row(fam, models[fam]))
        print()


if __name__ == "__main__":
    main()
