"""Replay a recorded or simulated file through the online predictor, frame by frame, optionally in real
time, and report the latency of every call and the errors against what happened next.

The positions are given to the predictor in the file's own coordinates (NGSIM: Local_X / Local_Y in feet,
front bumper; CommonRoad: x, y in metres) with the recording's transform, as a vehicle stack would.
"""
from __future__ import annotations

import time

import numpy as np
import pandas as pd

from ..data.sources import load_tracks
from ..data.tracks import FRAME_DT
from ..spec import spec_of
from .online import OnlinePredictor

REPORT_HORIZONS_S = (1.0, 3.0)  # seconds after t0 at which replay scores the predictions (where the future reaches)


def replay(model, source, recording: str | None = None, seconds: float = 30.0, hz: float = 10.0,
           realtime: bool = False, start: float | None = None, progress=None) -> dict:
    tracks = load_tracks([source])
    df = tracks.df
    rec = recording or tracks.recordings[0]
    if rec not in tracks.recordings:
        raise ValueError(f"{source}: no recording {rec!r}; it has {', '.join(tracks.recordings)}")
    d = df[df["recording"] == rec]
    per_s = int(round(1 / FRAME_DT))  # source frames per second
    step = max(1, int(round(per_s / hz)))
    frames = np.sort(d["frame"].unique())
    f0 = frames[0] if start is None else frames[0] + int(start * per_s)
    frames = frames[(frames >= f0) & (frames < f0 + seconds * per_s) & ((frames - f0) % step == 0)]
    if len(frames) == 0:
        raise ValueError(f"{source}: recording {rec} has no frames in the requested window")
    tf = tracks.transforms.get(rec)
    pred = OnlinePredictor(model, transform=tf)
    spec = spec_of(model)
    horizons = [(h, spec.step_at(h)) for h in REPORT_HORIZONS_S if spec.step_at(h) is not None]
    by_frame = {f: g for f, g in d[d["frame"].isin(frames)].groupby("frame")}
    truth = d.set_index(["vehicle_id", "frame"])[["lon", "lat"]]
    latencies, models_ms, sizes, errs = [], [], [], []
    t_start = time.perf_counter()
    for f in frames:
        g = by_frame.get(f)
        if g is None:
            continue
        t = (f - frames[0]) * FRAME_DT
        if realtime:
            wait = t_start + t - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        lengths = g["length"].to_numpy(float)
        road = g[["lon", "lat"]].to_numpy(float)
        xy = tf.road_to_source(road, lengths) if tf is not None else road
        out = pred.update(t, g["vehicle_id"].to_numpy(), xy, lanes=g["lane"].to_numpy(int), lengths=lengths)
        latencies.append(out.latency_ms)
        models_ms.append(out.model_ms)
        sizes.append(len(out.ids))
        # error at the report horizons for the vehicles whose history is full, in metres (road frame)
        full = out.observed.all(1)
        for k, vid in enumerate(out.ids):
            if not full[k]:
                continue
            for h_s, i in horizons:
                key = (vid, f + int(round(h_s * per_s)))
                if key in truth.index:
                    mu = out.mean[k, i]
                    ln = float(g.loc[g["vehicle_id"] == vid, "length"].iloc[0])
                    mu_road = tf.source_to_road(mu[None], ln)[0] if tf is not None else mu
                    errs.append((h_s, float(np.hypot(*(mu_road - truth.loc[key].to_numpy(float))))))
        if progress:
            progress(f"t={t:6.1f} s  vehicles={len(out.ids):3d}  latency={out.latency_ms:6.2f} ms")
    lat = np.asarray(latencies)
    e = pd.DataFrame(errs, columns=["horizon_s", "error_m"])
    return {"source": str(source), "recording": rec, "frames": len(lat), "hz": hz, "realtime": realtime,
            "vehicles_per_frame": float(np.mean(sizes)), "max_vehicles": int(np.max(sizes)),
            "latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                           "max": float(lat.max())},
            "model_ms_median": float(np.median(models_ms)),
            "rmse_m": {f"{h:g}s": float(np.sqrt((g["error_m"] ** 2).mean())) for h, g in e.groupby("horizon_s")},
            "error_points": len(e)}
