"""The fused pass with the TDE direct, by Winograd F(2,3) and by F(4,3), in alternating blocks of calls
(``fused`` / ``fused-winograd``'s tiles; README, Performance):

    python scripts/ab_winograd_tiles.py CHECKPOINT [THREADS] [BLOCKS]

Per path: the median over blocks of each block's median call (120 vehicles, batch 1), the fastest block,
the scene and vehicle stages timed inside the pass (``FusedPredictor.stage_times``, medians), and the
largest difference of the means from the eager model on the same scene.
"""
from __future__ import annotations

import sys
import time

import torch

from gstcn.deploy.export import example_inputs
from gstcn.deploy.fused import FusedPredictor
from gstcn.models.checkpoint import load_model


def main() -> None:
    model = load_model(sys.argv[1]).eval()
    threads = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    blocks = int(sys.argv[3]) if len(sys.argv) > 3 else 10
    x = example_inputs(120, 1, seed=0)
    paths = {"direct (fused)": FusedPredictor(model, threads, tde="kernel"),
             "Winograd F(2,3)": FusedPredictor(model, threads, tde="winograd", winograd_tile=2),
             "Winograd F(4,3)": FusedPredictor(model, threads, tde="winograd", winograd_tile=4)}
    for p in paths.values():
        for _ in range(20):
            p(*x)
    calls, stages = {k: [] for k in paths}, {k: [] for k in paths}
    for _ in range(blocks):
        for k, p in paths.items():
            t = []
            for _ in range(30):
                t0 = time.perf_counter()
                p(*x)
                t.append(time.perf_counter() - t0)
            calls[k].append(sorted(t)[len(t) // 2] * 1e3)
            stages[k].append(p.stage_times(*x))
    with torch.no_grad():
        eager = model(*x)
    med = lambda v: sorted(v)[len(v) // 2]
    for k, p in paths.items():
        diff = float((p(*x)[..., :2] - eager[..., :2]).abs().max())
        print(f"{k}: pass {med(calls[k]):.3f} ms (fastest block {min(calls[k]):.3f}); scene stage "
              f"{med([s for s, _ in stages[k]]):.3f} ms, vehicle stage {med([v for _, v in stages[k]]):.3f} ms; "
              f"means {diff:.2e} m from eager")


if __name__ == "__main__":
    main()
