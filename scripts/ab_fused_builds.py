"""A/B of two builds of the fused kernels on the fused-amx path, in one process (robust to this kind of
machine's slow phases): an earlier kernels/fused.cpp against the current one. An earlier build whose
fused-amx ran the GRUs in fp32 (before vehicle_stage_amx, e.g. b7db7ee) is handed the fp32 GRU weights.

    git show b7db7ee:src/gstcn/deploy/kernels/fused.cpp > /tmp/fused_old.cpp
    python scripts/ab_fused_builds.py CHECKPOINT /tmp/fused_old.cpp THREADS

Prints each build's largest mean difference from eager, the median call and the scene / vehicle stages
timed inside the pass. Calls come in blocks, one predictor at a time with a pause past the other's spin:
each predictor has its own team of spinning threads, so interleaving single calls would put 2 x THREADS
threads on the cores."""
import sys
import time

import numpy as np
import torch
from torch.utils.cpp_extension import load

from gstcn.deploy import fused
from gstcn.deploy.common import example_inputs
from gstcn.deploy.export import optimize
from gstcn.models.checkpoint import load_model

checkpoint, old_source, threads = sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 1
old = load(name="gstcn_ab_old", sources=[old_source], extra_cflags=fused.CFLAGS, verbose=False)
m = load_model(checkpoint).eval()
new_p = optimize(m, "fused-amx", threads=threads)
kernel, amx_gru = fused.load_kernel, fused._amx_gru
fused.load_kernel = lambda: old
if "vehicle_stage_amx" not in open(old_source).read():
    fused._amx_gru = fused._gate_padded  # a build with fp32 GRUs on the fused-amx path reads fp32 GRU weights
old_p = optimize(m, "fused-amx", threads=threads)
fused.load_kernel, fused._amx_gru = kernel, amx_gru
x = example_inputs(120, 1, seed=120)
with torch.no_grad():
    e = m(*x)
preds = {"previous build": old_p, "current build": new_p}
for name, p in preds.items():
    print(name, "largest mean difference from eager (m):", float((p(*x)[..., :2] - e[..., :2]).abs().max()))
ts, st = {k: [] for k in preds}, {k: [] for k in preds}
for p in preds.values():
    for _ in range(20):
        p(*x)
for _ in range(10):
    for k, p in preds.items():
        time.sleep(0.01)
        for _ in range(5):
            p(*x)
        for _ in range(40):
            t = time.perf_counter()
            p(*x)
            ts[k].append(time.perf_counter() - t)
        st[k] += [p.stage_times(*x) for _ in range(10)]
for k in preds:
    scene, vehicle = np.median(np.array(st[k]), 0)
    print(f"{k}: median call {np.median(ts[k]) * 1e3:.3f} ms, scene stage {scene:.3f} ms, "
          f"vehicle stage {vehicle:.3f} ms")
