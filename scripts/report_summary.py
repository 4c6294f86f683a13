"""One line per model of `gstcn evaluate --out` reports: RMSE avg of the means, NLL, the 68% / 95% ellipses'
coverage at 1..5 s and the largest coverage miss (points), the numbers the rules in docs/results/*/prereg.md
are judged on.

    python scripts/report_summary.py runs/eval-a.json [runs/eval-b.json ...]
"""
import json
import sys

for path in sys.argv[1:]:
    rep = json.loads(open(path).read())
    print(f"{path}: {rep['scenes']} {rep['split']} scenes of {rep.get('data', '?')}")
    for name, res in rep["results"].items():
        m = res["mean"]
        cov = {k: v for k, v in (m.get("coverage") or {}).items() if k in ("0.68", "0.95")}  # the rules' levels
        miss = max((abs(c - float(level)) * 100 for level, row in cov.items() for c in row), default=float("nan"))
        cells = "  ".join(f"{int(float(level) * 100)}%: " + " / ".join(f"{100 * c:.1f}" for c in row)
                          for level, row in cov.items())
        print(f"  {name:28s} rmse_avg {m['rmse_avg']:.4f}  nll {m.get('nll', float('nan')):.3f}  {cells}  "
              f"largest miss {miss:.1f}")
