"""Time the overlap detector (`gstcn.data.overlap.find_links`) and its peak memory.

    python docs/results/bench/overlap_links.py R [V N]     # e.g. 200 30 200
    python docs/results/bench/overlap_links.py --copies C  # e.g. 60

R highD-like recordings that share steps by chance: ids 1..V restarting in every recording, positions
written with 2 decimals (as highD's CSV), smooth speeds of 20-35 m/s with a slow drift, N frames at 10 Hz;
no two hold the same traffic, so no link should be found. Or ``--copies C``: C copies of one recording of
100 vehicles x 300 frames, every pair of which is linked (the same file given C times).
"""
import resource
import sys
import time

import numpy as np
import pandas as pd

from gstcn.data import overlap
from gstcn.data.tracks import SourceTransform, Tracks


def vehicles(rng, rec, V, N, decimals=None):
    for v in range(1, V + 1):
        speed = rng.uniform(20, 35) + np.cumsum(rng.normal(0, 0.05, N))
        lon, lat = np.cumsum(speed * 0.1), 3.5 * (v % 3) + np.cumsum(rng.normal(0, 0.003, N))
        if decimals is not None:
            lon, lat = np.round(lon, decimals), np.round(lat, decimals)
        yield pd.DataFrame({"recording": rec, "vehicle_id": v, "frame": np.arange(N), "lon": lon, "lat": lat,
                            "lane": 1, "length": 4.5, "width": 1.8, "vclass": 2})


rng = np.random.default_rng(0)
if sys.argv[1] == "--copies":
    R, V, N = int(sys.argv[2]), 100, 300
    base = pd.concat(vehicles(rng, "r0000", V, N), ignore_index=True)
    df = pd.concat([base.assign(recording=f"r{r:04d}") for r in range(R)], ignore_index=True)
    what = f"{R} copies of one recording of {V} vehicles x {N} frames"
else:
    R = int(sys.argv[1])
    V, N = (int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else (30, 200)
    df = pd.concat([p for r in range(R) for p in vehicles(rng, f"r{r:04d}", V, N, decimals=2)], ignore_index=True)
    what = f"{R} highD-like recordings, {V} vehicles x {N} frames each"
tf = SourceTransform(np.eye(2), np.zeros(2))
tracks = Tracks(df, {f"r{r:04d}": tf for r in range(R)})
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
links = overlap.find_links(tracks)
seconds = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(f"{what}: {len(links)} links, find_links {seconds:.1f} s; peak resident memory {peak / 1e3:.0f} MB "
      f"({before / 1e3:.0f} MB before find_links)")
