"""`gstcn bench evaluate`: how long `gstcn evaluate` takes per 1,000 scenes, per row of its report (a model,
a model's "(mixture)" row, CV), split into the predictor's forward passes and the scoring (metrics, best of
K, a mixture's Monte Carlo coverage), so that a long evaluation shows where its time goes before one waits
half an hour for it."""
from __future__ import annotations

import time

import torch

from ..console import machine
from ..data.batching import scene_loader
from ..errors import ConfigError
from ..evaluation.evaluate import _groups, evaluate_predictor
from ..evaluation.mixture import modes_of


def _forward_s(predict, ds, idx, batch_size: int) -> float:
    """Seconds of the predictor's forward passes alone over the scenes ``idx`` (batching included)."""
    t = time.perf_counter()
    with torch.no_grad():
        for b in scene_loader(ds, idx, batch_size):
            predict(*b.inputs)
    return time.perf_counter() - t


def bench_evaluate(predictors: dict, ds, split: str = "test", scenes: int = 200, k: int = 5,
                   by_history: bool = False, threads: int | None = None, batch_size: int = 128) -> dict:
    """Per row of the report on the first ``scenes`` scenes of ``split``: seconds of the whole evaluation
    and of the forward passes alone, per 1,000 scenes, and the estimate for the whole split."""
    if scenes < 1:
        raise ConfigError(f"--scenes {scenes}: time at least one scene")
    if threads:
        torch.set_num_threads(threads)
    every = ds.indices(split)
    if len(every) == 0:
        raise ValueError(f"the {split} split of this dataset is empty")
    idx = every[:scenes]
    groups = _groups(False, by_history, False, ds.spec.hz, False)
    rows = []
    per = 1000.0 / len(idx)
    for name, m in predictors.items():
        modes = modes_of(m)
        for mixture in (False, True) if modes is not None else (False,):
            # one batch first (which also puts the model in eval mode for the forward-only timing), so that
            # neither timing pays the one-time costs (imports, allocations)
            evaluate_predictor(m, ds, idx[:min(len(idx), 8)], k, 0, batch_size, groups=groups, mixture=mixture)
            t = time.perf_counter()
            evaluate_predictor(m, ds, idx, k, 0, batch_size, groups=groups, mixture=mixture)
            total = time.perf_counter() - t
            fwd = _forward_s(modes if mixture else m, ds, idx, batch_size)
            rows.append({"model": f"{name} (mixture)" if mixture else name, "scenes": int(len(idx)),
                         "s_per_1000_scenes": total * per, "forward_s_per_1000_scenes": fwd * per,
                         "scoring_share": max(0.0, total - fwd) / total if total > 0 else 0.0,
                         "split_estimate_min": total / len(idx) * len(every) / 60})
    return {"machine": machine(), "split": split, "split_scenes": int(len(every)), "k": k,
            "by_history": by_history, "rows": rows}


def format_evaluate(res: dict) -> str:
    lines = [f"| row | s per 1,000 scenes | forward only | scoring share | whole {res['split']} split "
             f"({res['split_scenes']} scenes) |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['model']} | {r['s_per_1000_scenes']:.1f} | {r['forward_s_per_1000_scenes']:.1f} | "
                     f"{100 * r['scoring_share']:.0f}% | {r['split_estimate_min']:.1f} min |")
    return "\n".join(lines)
