"""Time the overlap detector (`gstcn.data.overlap.find_links`) on highD-like recordings that share steps by
chance: ids 1..V restarting in every recording, positions written with 2 decimals (as highD's CSV), smooth
speeds of 20-35 m/s with a slow drift, N frames at 10 Hz; no two recordings hold the same traffic, so no
link should be found.

    python docs/results/bench/overlap_links.py R [V N]     # e.g. 200 30 200
"""
import sys
import time

import numpy as np
import pandas as pd

from gstcn.data import overlap
from gstcn.data.tracks import SourceTransform, Tracks

R = int(sys.argv[1])
V, N = (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else (30, 200)
rng = np.random.default_rng(0)
rows = []
for r in range(R):
    for v in range(1, V + 1):
        speed = rng.uniform(20, 35) + np.cumsum(rng.normal(0, 0.05, N))
        rows.append(pd.DataFrame({
            "recording": f"r{r:04d}", "vehicle_id": v, "frame": np.arange(N),
            "lon": np.round(np.cumsum(speed * 0.1), 2),
            "lat": np.round(3.5 * (v % 3) + np.cumsum(rng.normal(0, 0.003, N)), 2),
            "lane": 1, "length": 4.5, "width": 1.8, "vclass": 2}))
tf = SourceTransform(np.eye(2), np.zeros(2))
tracks = Tracks(pd.concat(rows, ignore_index=True), {f"r{r:04d}": tf for r in range(R)})
t0 = time.perf_counter()
links = overlap.find_links(tracks)
seconds = time.perf_counter() - t0
print(f"{R} recordings, {V} vehicles x {N} frames each: {len(links)} links, find_links {seconds:.1f} s")
