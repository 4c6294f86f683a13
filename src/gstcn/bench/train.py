"""`gstcn bench train`: scenes per second of full training steps (forward, backward, Adam) of each learned
model, and the scenes per second the data loader (``collate_scenes``) delivers from a prepared dataset, so
one sees whether data preparation could ever be the bottleneck."""
from __future__ import annotations

import time

import numpy as np
import torch

from ..console import machine
from ..data.batching import SceneBatch
from ..deploy.export import example_inputs
from ..models import registry
from ..spec import DEFAULT_SPEC
from ..training.loss import training_loss


def bench_train(archs=None, batch: int = 32, vehicles: int = 15, steps: int = 10, warmup: int = 2,
                data: str | None = None, threads: int | None = None, spec=DEFAULT_SPEC) -> dict:
    """Training steps per second (scenes/s) per model (default: every trained model of the registry), and
    the data loader's scenes/s. Scenes of ``spec`` (the data's where ``data`` is given)."""
    if threads:
        torch.set_num_threads(threads)
    ds = None
    if data:
        from ..data.scenes import SceneDataset

        ds = SceneDataset.load(data)
        spec = ds.spec
    rows = []
    T, F = spec.hist_steps, spec.fut_steps
    full, hm, vm = example_inputs(vehicles, batch, spec, seed=1, points=T + F)
    b = SceneBatch(hist=full[:, :, :T], hist_mask=hm[:, :, :T], fut=full[:, :, T:], fut_mask=hm[:, :, T:],
                   veh_mask=vm, centre=torch.zeros(batch, dtype=torch.long), origin=torch.zeros(batch, 2),
                   track=torch.zeros(batch, vehicles, dtype=torch.long), scene=torch.arange(batch))
    for arch in archs or registry.names(trained=True):
        torch.manual_seed(0)
        m = registry.build_model(arch, spec=spec).train()
        opt = torch.optim.Adam(m.parameters(), lr=1e-3)

        def step(m=m, opt=opt):
            opt.zero_grad()
            training_loss(m, b).backward()
            opt.step()
        for _ in range(warmup):
            step()
        t = time.perf_counter()
        for _ in range(steps):
            step()
        dt = (time.perf_counter() - t) / steps
        rows.append({"model": registry.display(arch), "batch": batch, "vehicles": vehicles, "ms_per_step": dt * 1e3,
                     "scenes_per_s": batch / dt})
    loader = None
    if ds is not None:
        from ..data.batching import collate_scenes

        idx = np.random.default_rng(0).permutation(len(ds))
        n = min(len(ds), 200 * batch)
        t = time.perf_counter()
        for k in range(0, n, batch):
            collate_scenes(ds, idx[k:k + batch])
        dt = time.perf_counter() - t
        loader = {"data": str(data), "scenes": n, "scenes_per_s": n / dt,
                  "mean_vehicles_per_scene": float(ds.sc_n.mean())}
    return {"machine": machine(), "rows": rows, "loader": loader}


def format_train(res: dict) -> str:
    lines = ["| model | batch x vehicles | ms per step | scenes/s |", "|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['model']} | {r['batch']} x {r['vehicles']} | {r['ms_per_step']:.1f} | "
                     f"{r['scenes_per_s']:.0f} |")
    ld = res.get("loader")
    if ld:
        fastest = max(r["scenes_per_s"] for r in res["rows"])
        lines.append(f"\ndata loader on {ld['data']} ({ld['mean_vehicles_per_scene']:.1f} vehicles per scene): "
                     f"{ld['scenes_per_s']:.0f} scenes/s, {ld['scenes_per_s'] / fastest:.1f}x the fastest "
                     f"training step")
    return "\n".join(lines)


