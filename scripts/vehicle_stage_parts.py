"""The AMX vehicle stage (vehicle_stage_amx) on one thread, timed as it is and with one part left out at
a time (gates, output layer, hidden products, the state's split into bf16, input products: builds of
kernels/fused.cpp with that call switched off), or with the gates' slot count changed (--slots).

    python scripts/vehicle_stage_parts.py CHECKPOINT [VEHICLES]
    python scripts/vehicle_stage_parts.py CHECKPOINT [VEHICLES] --slots 1 2 4 6   (also the fp32 vehicle_stage)

VEHICLES defaults to 60, one of two threads' share of 120.

The parts' times are the differences to "as is" (roughly additive); the left-out builds compute wrong
outputs and are only timed."""
import sys
import time

import numpy as np
import torch
from torch.utils.cpp_extension import load

from gstcn.deploy import fused
from gstcn.deploy.common import example_inputs
from gstcn.models.checkpoint import load_model

args = sys.argv[1:]
slots = [int(a) for a in args[args.index("--slots") + 1:]] if "--slots" in args else []
args = args[:args.index("--slots")] if "--slots" in args else args
checkpoint, n = args[0], int(args[1]) if len(args) > 1 else 60
src = open(fused.SOURCE).read()
off = {"no gates": "gates_rows(s.gi[g] + t * 16 * G3",
       "no output layer": "output_layer<16>(s.h[g], Hp, H, hw, hb, O, out",
       "no hidden products": "tile_products(s.hi[g], s.lo[g], KBh,",
       "no hidden split": "split_rows(s.h[g], Hp, 16,",
       "no input products": "tile_products(s.hi[g], s.lo[g], w.KBi,"}
variants = {"as is": src}
if slots:
    for k in slots:
        variants[f"{k} slots"] = src.replace("constexpr int kSlots = 4;", f"constexpr int kSlots = {k};")
else:
    for name, call in off.items():
        assert src.count(call) == 1, call
        variants[name] = src.replace(call, "if (0) " + call)
mods = {}
for i, (k, v) in enumerate(variants.items()):
    path = f"/tmp/gstcn_vehicle_parts_{i}.cpp"
    open(path, "w").write(v)
    mods[k] = load(name=f"gstcn_vparts_{i}_{abs(hash(v)) % 10**8}", sources=[path], extra_cflags=fused.CFLAGS,
                   verbose=False)
m = load_model(checkpoint).eval()
x = example_inputs(120, 1, seed=120)
with torch.no_grad():
    seq = m.scene_stage(*x).contiguous()
amx, f32 = fused.FusedVehicleStage(m, 1, amx=True), fused.FusedVehicleStage(m, 1)
raw = torch.empty(120, 25, 5)
fs = {}
for k, mod in mods.items():
    fs[f"{k}, AMX"] = lambda mod=mod: mod.vehicle_stage_amx(seq, *amx.weights, raw, 0, n)
    if slots:
        fs[f"{k}, fp32"] = lambda mod=mod: mod.vehicle_stage(seq, *f32.weights, raw, 0, n)
ts = {q: [] for q in fs}
for _ in range(20):
    for f in fs.values():
        f()
for _ in range(300):
    for q, f in fs.items():
        t = time.perf_counter()
        f()
        ts[q].append(time.perf_counter() - t)
for q, v in ts.items():
    print(f"{n} vehicles, 1 thread, {q}: median {np.median(v) * 1e3:.3f} ms, p10 {np.percentile(v, 10) * 1e3:.3f}")
