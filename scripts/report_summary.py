"""One line per model of `gstcn evaluate --out` reports: RMSE avg of the means, NLL, the 68% / 95% ellipses'
coverage at 1..5 s, the largest and the mean coverage miss over those cells (points), the numbers the rules
in docs/results/*/prereg.md are judged on. With --groups, one more line per vehicle group of each model
(`gstcn evaluate --by-speed`, `--by-past-cv`, ...), with the group's vehicles at the last horizon and its
means' RMSE at the first (empty groups left out).

    python scripts/report_summary.py [--groups] runs/eval-a.json [runs/eval-b.json ...]
"""
import json
import sys


def line(name: str, m: dict, indent: str, groups: bool) -> str:
    cov = {k: v for k, v in (m.get("coverage") or {}).items() if k in ("0.68", "0.95")}  # the rules' levels
    misses = [abs(c - float(level)) * 100 for level, row in cov.items() for c in row]
    miss = max(misses, default=float("nan"))
    mean_miss = sum(misses) / len(misses) if misses else float("nan")
    cells = "  ".join(f"{int(float(level) * 100)}%: " + " / ".join(f"{100 * c:.1f}" for c in row)
                      for level, row in cov.items())
    first = f"rmse {m['horizons_s'][0]:g}s {m['rmse'][0]:.3f}  " if groups else ""
    points = f" ({m['vehicle_points_at_horizon']:,} at the last horizon)" if groups else ""
    return (f"{indent}{name + points:28s} {first}rmse_avg {m['rmse_avg']:.4f}  nll {m.get('nll', float('nan')):.3f}  "
            f"{cells}  largest miss {miss:.1f}  mean miss {mean_miss:.2f}")


args = sys.argv[1:]
groups = "--groups" in args
for path in (p for p in args if p != "--groups"):
    rep = json.loads(open(path).read())
    print(f"{path}: {rep['scenes']} {rep['split']} scenes of {rep.get('data', '?')}")
    for name, res in rep["results"].items():
        print(line(name, res["mean"], "  ", groups))
        for g, m in (res.get("groups") or {}).items() if groups else ():
            if m["vehicle_points_at_horizon"]:  # a group without vehicles has no numbers
                print(line(g, m, "    ", groups))
