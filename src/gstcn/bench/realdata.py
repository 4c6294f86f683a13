"""What `gstcn bench infer --data DATA.npz` adds on real prepared scenes: int8 calibration scenes, every
path's accuracy against fp32 eager, and the throughput mode.

* ``calibration_batches``: scenes of the train split, one per batch (the online case), for onnxruntime's
  static int8 quantization; never the test split.
* ``path_accuracy``: on the test split, each path's largest |mean - fp32 eager mean| (m) and its RMSE at
  1..5 s next to fp32 eager's (the reduced-precision paths are judged by this as well as by time).
* ``throughput``: many scenes per call for offline evaluation: the test split in batches of B scenes,
  padded to the largest vehicle count in each batch, in the split's order or sorted by vehicle count
  (buckets of similar size pad less); scenes per second and the padding waste (padded vehicle slots /
  all slots).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from ..data.batching import collate_scenes
from ..data.scenes import SceneDataset
from ..evaluation.metrics import TrajectoryMetrics


def _split(ds: SceneDataset, name: str, limit: int | None = None) -> np.ndarray:
    idx = ds.indices(name)
    if len(idx) == 0:
        raise ValueError(f"the prepared data has no {name} scenes")
    return idx[:limit] if limit else idx


def calibration_batches(ds: SceneDataset, scenes: int = 64, seed: int = 0) -> list[tuple]:
    idx = _split(ds, "train")
    pick = np.random.default_rng(seed).choice(idx, size=min(scenes, len(idx)), replace=False)
    return [collate_scenes(ds, [i]).inputs for i in pick]


@torch.no_grad()
def path_accuracy(paths, ds: SceneDataset, reference, limit: int | None = None) -> list[dict]:
    """paths: (label, kind, predictor). Test scenes one per call; the reference is fp32 eager."""
    idx = _split(ds, "test", limit)
    batches = [collate_scenes(ds, [i]) for i in idx]
    ref = [reference(*b.inputs)[..., :2] for b in batches]
    base = TrajectoryMetrics(ds.spec)  # the fp32 eager RMSE every path is compared with
    for b, r in zip(batches, ref):
        base.update(r, b.fut, b.fut_mask, b.centre)
    base_rmse = base.compute()["rmse"]
    rows = []
    for label, kind, fn in paths:
        m = TrajectoryMetrics(ds.spec)
        worst = 0.0
        for b, r in zip(batches, ref):
            mu = torch.as_tensor(fn(*b.inputs))[..., :2].float()
            vm = b.veh_mask
            worst = max(worst, float((mu[vm].double() - r[vm].double()).abs().max()))
            m.update(mu, b.fut, b.fut_mask, b.centre)
        res = m.compute()
        rows.append({"path": label, "kind": kind, "max_mean_diff_m": worst, "rmse": res["rmse"],
                     "rmse_avg": res["rmse_avg"], "scenes": len(idx)})
    for r in rows:
        r["rmse_vs_eager"] = [a / b - 1 for a, b in zip(r["rmse"], base_rmse)]
        r["worst_rmse_change"] = max(abs(x) for x in r["rmse_vs_eager"])
    return rows


@torch.no_grad()
def throughput(paths, ds: SceneDataset, batch_sizes=(1, 16, 64), repeats: int = 3, limit: int | None = None
               ) -> list[dict]:
    idx = _split(ds, "test", limit)
    n = ds.sc_n[idx]
    rows = []
    for order_name, order in (("as split", np.arange(len(idx))), ("sorted by vehicles", np.argsort(n, kind="stable"))):
        for bs in batch_sizes:
            groups = [idx[order[k:k + bs]] for k in range(0, len(idx), bs)]
            batches = [collate_scenes(ds, g).inputs for g in groups]  # gathered outside the timed part
            slots = sum(int(b[2].numel()) for b in batches)
            waste = 1.0 - float(n.sum()) / slots
            for label, kind, fn in paths:
                best = float("inf")
                for _ in range(repeats):
                    t = time.perf_counter()
                    for b in batches:
                        fn(*b)
                    best = min(best, time.perf_counter() - t)
                rows.append({"path": label, "kind": kind, "order": order_name, "batch_scenes": bs,
                             "scenes": len(idx), "seconds": best, "scenes_per_s": len(idx) / best,
                             "vehicles_per_s": float(n.sum()) / best, "padding_waste": waste})
    return rows


def format_accuracy(rows) -> str:
    lines = ["| path | largest mean difference from fp32 eager (m) | RMSE 1..5 s (m) | change vs fp32 eager |",
             "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['path']} | {r['max_mean_diff_m']:.3g} | {' / '.join(f'{x:.3f}' for x in r['rmse'])} | "
                     f"{' / '.join(f'{100 * x:+.2f}%' for x in r['rmse_vs_eager'])} |")
    return "\n".join(lines)


def format_throughput(rows) -> str:
    lines = ["| path | order | scenes per call | scenes/s | vehicles/s | padding waste |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['path']} | {r['order']} | {r['batch_scenes']} | {r['scenes_per_s']:.0f} | "
                     f"{r['vehicles_per_s']:.0f} | {100 * r['padding_waste']:.0f}% |")
    return "\n".join(lines)
