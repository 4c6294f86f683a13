"""Where the fused-amx pass spends its time, for one or several builds of kernels/fused.cpp side by side:
each build's largest mean difference from eager, then per block of 30 calls the kernels-only call and
the stages from the pass's clock stamps (spatial + tail, TDE, vehicle stage), the median over the blocks
and the best block. Blocks alternate between the builds, one predictor at a time (each has its own
spinning threads).

    python scripts/kernel_variants.py CHECKPOINT [NAME=SOURCE.cpp ...]   (default: the current source)
    THREADS=1 BLOCKS=8 python scripts/kernel_variants.py ...

A variant is a copy of the source with one change (e.g. a part switched off with ``if (0)``)."""
import os
import sys
import time

import numpy as np
import torch
from torch.utils.cpp_extension import load

from gstcn.deploy import fused
from gstcn.deploy.common import example_inputs
from gstcn.deploy.export import optimize
from gstcn.models.checkpoint import load_model

checkpoint, builds = sys.argv[1], sys.argv[2:] or [f"current={fused.SOURCE}"]
threads, blocks, calls = int(os.environ.get("THREADS", 2)), int(os.environ.get("BLOCKS", 12)), 30
m = load_model(checkpoint).eval()
x = example_inputs(120, 1, seed=120)
with torch.no_grad():
    e = m(*x)
preds, kernel = {}, fused.load_kernel
for i, arg in enumerate(builds):
    name, path = arg.split("=", 1)
    src = open(path).read()
    mod = load(name=f"gstcn_variant_{i}_{abs(hash(src)) % 10**8}", sources=[path], extra_cflags=fused.CFLAGS,
               verbose=False)
    fused.load_kernel = lambda mod=mod: mod
    preds[name] = optimize(m, "fused-amx", threads=threads)
fused.load_kernel = kernel
for k, p in preds.items():
    diff = float((torch.as_tensor(p(*x))[..., :2] - e[..., :2]).abs().max())
    print(k, "largest mean difference from eager (m):", diff)
res = {k: [] for k in preds}
for _ in range(blocks):
    for k, p in preds.items():
        time.sleep(0.01)
        for _ in range(20):
            p(*x)
        for _ in range(calls):
            st = torch.empty(threads, 4, dtype=torch.float64)
            t = time.perf_counter()
            p._kernels_only(*x, stamps=st)
            dt = time.perf_counter() - t
            s = st.numpy()
            res[k].append([dt * 1e6, s[:, 1].max() - s[:, 0].min(), s[:, 2].max() - s[:, 1].max(),
                           s[:, 3].max() - s[:, 2].max()])
for k, v in res.items():
    med = np.median(np.array(v).reshape(blocks, calls, 4), 1)
    print(f"{k} ({threads} threads, 120 vehicles): call, spatial + tail, TDE, vehicle stage (us): median "
          f"{np.round(np.median(med, 0), 1)}, best block {np.round(med.min(0), 1)}")
