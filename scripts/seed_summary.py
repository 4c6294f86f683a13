"""Mean +- sd over seeds of one model's `gstcn evaluate --out` reports: the README's "seeds 0-4 (mean ± sd)" rows.

One report per seed (each with one model besides the CV baselines, `--model` picks it, default GSTCN): RMSE of
the means at 1..5 s and its average, for all vehicles, the centre one and each vehicle group the report holds
(`--by-history`: full history / entered during history); best of K; NLL; the average as a multiple of each CV
baseline's (the same scenes in every report); each seed's average; and the 68% / 95% ellipses' coverage range
over seeds and horizons.

    python scripts/seed_summary.py docs/results/mona-merge/rtm-s{0,1,2,3,4}-eval.json
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def mean_sd(rows) -> str:
    a = np.asarray(rows, float)
    return " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in zip(a.mean(0), a.std(0, ddof=1) if len(a) > 1 else 0 * a[0]))


def load(paths, model: str) -> tuple[list[dict], list[dict]]:
    """(reports, the model's results in each): a clear error naming the file that is unreadable, lacks the
    model, or scores other scenes than the first (data, split, scene count or the CV baselines' errors)."""
    reps, models = [], []
    for p in paths:
        try:
            with open(p) as f:
                rep = json.load(f)
            results = rep["results"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"{p}: not a `gstcn evaluate` report.json ({exc!r})") from exc
        if model not in results:
            raise SystemExit(f"{p}: no model {model!r} (it has {', '.join(results)}; pick one with --model)")
        if reps:
            first = reps[0]
            same = [k for k in ("data", "split", "scenes") if rep.get(k) != first.get(k)]
            same += [k for k in first["results"] if k.startswith("CV") and k in results
                     and results[k]["mean"]["rmse"] != first["results"][k]["mean"]["rmse"]]
            if same:
                raise SystemExit(f"{p}: scores other scenes than {paths[0]} ({', '.join(same)} differ); seeds are "
                                 "summed up on one test set")
        reps.append(rep)
        models.append(results[model])
    return reps, models


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", help="report.json of `gstcn evaluate --out`, one per seed")
    ap.add_argument("--model", default="GSTCN", help="the model's name in the reports (default GSTCN)")
    a = ap.parse_args(argv)
    reps, models = load(a.reports, a.model)
    best = next((k for k in models[0] if k.startswith("best_of_")), None)
    hs = models[0]["mean"].get("horizons_s") or [1, 2, 3, 4, 5]
    label = f"({hs[0]:g}..{hs[-1]:g} s | avg)"

    def row(name, pick):
        vals = [pick(m) for m in models]
        print(f"{name:32s} {mean_sd([v + [float(np.mean(v))] for v in vals])}   {label}")

    print(f"{len(reps)} reports, {reps[0].get('scenes')} {reps[0].get('split')} scenes, model {a.model}")
    row("mean, all", lambda m: m["mean"]["rmse"])
    row("mean, centre", lambda m: m["mean"]["rmse_centre"])
    if best:
        row(f"{best}, all", lambda m: m[best]["rmse"])
    for g in models[0].get("groups", {}):
        if np.isfinite(models[0]["groups"][g]["rmse_avg"]):
            row(f"mean, {g}", lambda m, g=g: m["groups"][g]["rmse"])
    nll = [m["mean"]["nll"] for m in models]
    print(f"{'NLL':32s} {np.mean(nll):.3f} ± {np.std(nll, ddof=1) if len(nll) > 1 else 0:.3f}")
    avg = [m["mean"]["rmse_avg"] for m in models]
    print(f"{'each seed, mean avg':32s} " + " / ".join(f"{v:.3f}" for v in avg))
    for base in (k for k in reps[0]["results"] if k.startswith("CV")):
        cv = reps[0]["results"][base]["mean"]
        b = cv["rmse_avg"]
        below = all((np.array(m["mean"]["rmse"]) < np.array(cv["rmse"])).all() for m in models)
        print(f"{'x ' + base:32s} {np.mean(avg) / b:.3f} (its avg {b:.3f} m; per seed "
              f"{min(avg) / b:.3f}-{max(avg) / b:.3f}); below it at every horizon for every seed: {below}")
    for level in ("0.68", "0.95"):
        cov = np.array([m["mean"]["coverage"][level] for m in models]) * 100
        print(f"{level} ellipses: {cov.min():.1f}-{cov.max():.1f}% over seeds and horizons; mean per horizon "
              + " / ".join(f"{c:.1f}" for c in cov.mean(0)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
