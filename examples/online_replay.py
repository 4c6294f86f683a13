"""Replay a file through gstcn's online predictor in real time, as a vehicle stack would call it.

    python examples/online_replay.py runs/demo/best.ckpt sim.txt --seconds 20

Each 10 Hz frame gives the tracked vehicles' ids and positions (in the file's own coordinates); the
predictor keeps their history (as long as the model's scene spec says: 3 s by default) and returns the
predicted Gaussians of the model's future (5 s by default) for all of them, with the latency of the call. (`gstcn replay` is the same loop as a command.)
"""
import argparse
import time

import numpy as np

from gstcn.data.sources import load_tracks
from gstcn.deploy.online import OnlinePredictor
from gstcn.models.checkpoint import load_model

ap = argparse.ArgumentParser()
ap.add_argument("checkpoint")
ap.add_argument("source")
ap.add_argument("--seconds", type=float, default=20.0)
a = ap.parse_args()

tracks = load_tracks([a.source])
rec = tracks.recordings[0]
tf = tracks.transforms.get(rec)
d = tracks.df[tracks.df["recording"] == rec]
predictor = OnlinePredictor(load_model(a.checkpoint), transform=tf)
frames = np.sort(d["frame"].unique())
frames = frames[frames < frames[0] + a.seconds * 10]
t0 = time.perf_counter()
for f in frames:
    g = d[d["frame"] == f]
    t = (f - frames[0]) / 10
    time.sleep(max(0.0, t0 + t - time.perf_counter()))  # real time: one frame every 0.1 s
    xy = g[["lon", "lat"]].to_numpy()
    if tf is not None:  # the stack sees the sensor's own coordinates
        xy = tf.road_to_source(xy, g["length"].to_numpy())
    out = predictor.update(t, g["vehicle_id"].to_numpy(), xy, lanes=g["lane"].to_numpy(),
                           lengths=g["length"].to_numpy())
    if f % 10 == 0:
        first = out.ids[0]
        mu, cov = out.by_id(first)
        print(f"t={t:5.1f} s  {len(out.ids):3d} vehicles  {out.latency_ms:6.2f} ms  "
              f"vehicle {first} in {predictor.spec.fut_seconds:g} s: ({mu[-1, 0]:.1f}, {mu[-1, 1]:.1f}) +- {np.sqrt(cov[-1, 0, 0]):.1f}")
lat = np.asarray(predictor.latencies)
print(f"{len(lat)} calls: median {np.median(lat):.2f} ms, 95th percentile {np.percentile(lat, 95):.2f} ms")
