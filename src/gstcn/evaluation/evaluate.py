"""Evaluate predictors (GSTCN, CV Kalman filter, ...) on the same test scenes; tables as text/JSON/CSV."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import torch

from ..data.batching import scene_loader
from ..data.scenes import SceneDataset
from .metrics import MetricAccumulator, best_of_k


@torch.no_grad()
def evaluate_predictor(model, ds: SceneDataset, indices, k: int = 5, seed: int = 0, batch_size: int = 128,
                       transform=None, groups=None) -> dict:
    """Deterministic means and best-of-k samples, all vehicles and centre vehicle.

    ``transform`` alters the gathered scenes before batching (robustness cases); ``groups(batch)`` may
    return {name: vehicle mask [B, N]} to get the metrics of subsets of vehicles as well (under
    ``"groups"``)."""
    if hasattr(model, "eval"):
        model.eval()
    det = MetricAccumulator(ds.config.fut_steps, ds.config.hz)
    bok = MetricAccumulator(ds.config.fut_steps, ds.config.hz)
    gen = torch.Generator().manual_seed(seed)
    sub: dict = {}
    for b in scene_loader(ds, indices, batch_size, transform=transform):
        p = model(b["hist"], b["hist_mask"], b["veh_mask"]).double()
        fut = b["fut"].double()
        det.update(p[..., :2], fut, b["fut_mask"], b["centre"], p)
        if k > 0:
            s = best_of_k(p, fut, b["fut_mask"], k, gen)
            bok.update(s, fut, b["fut_mask"], b["centre"])
        if groups is not None:
            for name, gm in groups(b).items():
                acc = sub.setdefault(name, MetricAccumulator(ds.config.fut_steps, ds.config.hz))
                acc.update(p[..., :2], fut, b["fut_mask"] & gm[..., None], b["centre"], p)
    out = {"mean": det.result()}
    if k > 0:
        out[f"best_of_{k}"] = bok.result()
    if groups is not None:
        out["groups"] = {name: acc.result() for name, acc in sub.items()}
    return out


def evaluate_all(predictors: dict, ds: SceneDataset, split: str = "test", k: int = 5, seed: int = 0) -> dict:
    idx = ds.indices(split)
    if len(idx) == 0:
        raise ValueError(f"the {split} split of this dataset is empty")
    res = {name: evaluate_predictor(m, ds, idx, k, seed) for name, m in predictors.items()}
    return {"split": split, "scenes": int(len(idx)), "k": k, "seed": seed, "results": res}


def table_rows(report: dict) -> list[dict]:
    rows = []
    for name, r in report["results"].items():
        for mode, m in r.items():
            for who, key in (("all", "rmse"), ("centre", "rmse_centre")):
                row = {"model": name, "prediction": mode, "vehicles": who}
                for h, v in zip(m["horizons_s"], m[key]):
                    row[f"rmse_{h:g}s"] = round(v, 3)
                row["rmse_avg"] = round(m[key + "_avg"], 3)
                if who == "all":
                    row.update(ade=round(m["ade"], 3), fde=round(m["fde"], 3),
                               nll=round(m["nll"], 3) if m["nll"] == m["nll"] else "")
                rows.append(row)
    return rows


def format_table(report: dict) -> str:
    """Markdown table: one row per model / prediction mode / vehicle set."""
    rows = table_rows(report)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    return "\n".join(lines)


def write_report(report: dict, out: str | Path) -> tuple[Path, Path]:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    js = out.with_suffix(".json")
    js.write_text(json.dumps(report, indent=2))
    cs = out.with_suffix(".csv")
    rows = table_rows(report)
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(cs, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    return js, cs
