"""Replay a recorded or simulated file through the online predictor, frame by frame, optionally in real
time, and report the latency of every call and the errors against what happened next.

The positions are given to the predictor in the file's own coordinates (NGSIM: Local_X / Local_Y in feet,
front bumper, the per-vehicle files' local_x / local_y in metres; CommonRoad: x, y in metres) with the
recording's transform, as a vehicle stack would.
"""
from __future__ import annotations

import time

import numpy as np
import pandas as pd
import torch

from ..data.sources import load_tracks, reads_lanelets
from ..data.tracks import FRAME_DT, LANE_NUMBERINGS, ROAD_FRAMES
from ..errors import ConfigError
from ..evaluation.metrics import COVERAGE_LEVELS
from ..gaussian import ellipse_radius2
from ..spec import spec_of
from .online import OnlinePredictor

REPORT_HORIZONS_S = (1.0, 3.0)  # seconds after t0 at which replay scores the predictions (where the future reaches)


def replay(model, source, recording: str | None = None, seconds: float = 30.0, hz: float = 10.0,
           realtime: bool = False, start: float | None = None, progress=None, adapt=None,
           road_frame: str = ROAD_FRAMES[0], lanes: str = LANE_NUMBERINGS[0],
           neighbourhood: str = "scene") -> dict:
    """Replay ``seconds`` of one recording at ``hz`` (the tracks' 10 Hz or a whole fraction of it: 5, 2.5,
    2); ``adapt``: a ``SpreadAdapter`` handed to the online predictor (its spread recalibrated from its own
    errors as the replay goes); ``road_frame`` / ``lanes``: how a CommonRoad file is read (as ``gstcn
    prepare``'s flags; the model's training data's); ``neighbourhood``: the online predictor's. Returns
    latencies, the RMSE and the share of true positions inside the 68% / 95% ellipses at the report horizons."""
    per_s = int(round(1 / FRAME_DT))  # track frames per second
    step = per_s / hz if hz > 0 else 0.0
    if not (step >= 1 and abs(step - round(step)) < 1e-9):
        raise ConfigError(f"--hz {hz:g}: frames are fed at the tracks' {per_s} Hz or a whole fraction of it "
                          f"({per_s}, {per_s / 2:g}, {per_s / 3:g}, ... Hz)")
    step = int(round(step))
    tracks = load_tracks([source], road_frame=road_frame, lanes=lanes)
    df = tracks.df
    rec = recording or tracks.recordings[0]
    if rec not in tracks.recordings:
        raise ValueError(f"{source}: no recording {rec!r}; it has {', '.join(tracks.recordings)}")
    d = df[df["recording"] == rec]
    frames = np.sort(d["frame"].unique())
    f0 = frames[0] if start is None else frames[0] + int(start * per_s)
    frames = frames[(frames >= f0) & (frames < f0 + seconds * per_s) & ((frames - f0) % step == 0)]
    if len(frames) == 0:
        raise ValueError(f"{source}: recording {rec} has no frames in the requested window")
    tf = tracks.transforms.get(rec)
    pred = OnlinePredictor(model, transform=tf, adapt=adapt, neighbourhood=neighbourhood)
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
        # each level's squared ellipse radius per step, of this call's distribution (the t's, if it has dof)
        dof = None if out.dof is None else torch.as_tensor(out.dof, dtype=torch.float64)
        r2 = np.stack([np.broadcast_to(np.asarray(ellipse_radius2(p, dof), float), (spec.fut_steps,))
                       for p in COVERAGE_LEVELS])
        for k, vid in enumerate(out.ids):
            if not full[k]:
                continue
            for h_s, i in horizons:
                key = (vid, f + int(round(h_s * per_s)))
                if key in truth.index:
                    mu = out.mean[k, i]
                    ln = float(g.loc[g["vehicle_id"] == vid, "length"].iloc[0])
                    true_road = truth.loc[key].to_numpy(float)
                    mu_road = tf.source_to_road(mu[None], ln)[0] if tf is not None else mu
                    # the ellipse in the caller's coordinates, where the predictor gives it
                    true_src = tf.road_to_source(true_road[None], ln)[0] if tf is not None else true_road
                    e = true_src - mu
                    d2 = float(e @ np.linalg.solve(out.cov[k, i], e))
                    inside = (d2 <= r2[:, i]).tolist()
                    errs.append((h_s, float(np.hypot(*(mu_road - true_road))), *inside))
        if progress:
            progress(f"t={t:6.1f} s  vehicles={len(out.ids):3d}  latency={out.latency_ms:6.2f} ms")
    lat = np.asarray(latencies)
    e = pd.DataFrame(errs, columns=["horizon_s", "error_m"] + [f"in_{p:g}" for p in COVERAGE_LEVELS])
    return {"source": str(source), "recording": rec, "frames": len(lat), "hz": per_s / step, "realtime": realtime,
            "neighbourhood": neighbourhood,
            "vehicles_per_frame": float(np.mean(sizes)), "max_vehicles": int(np.max(sizes)),
            "latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
                           "max": float(lat.max())},
            "model_ms_median": float(np.median(models_ms)),
            "rmse_m": {f"{h:g}s": float(np.sqrt((g["error_m"] ** 2).mean())) for h, g in e.groupby("horizon_s")},
            "inside_ellipse": {f"{p:.0%}": {f"{h:g}s": float(g[f"in_{p:g}"].mean()) for h, g in e.groupby("horizon_s")}
                               for p in COVERAGE_LEVELS},
            "error_points": len(e)} | ({"adapt_spread": adapt.record()} if adapt is not None else {}) \
        | ({"road_frame": road_frame, "lanes": lanes} if reads_lanelets(tracks.source) else {})
