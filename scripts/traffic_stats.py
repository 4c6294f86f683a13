"""Traffic statistics of recordings, to compare the simulation with real data (issue 12, item 3).

    python scripts/traffic_stats.py ../shared/data/ngsim-us101-partial
    python scripts/traffic_stats.py sim.txt

Prints, from the tracks table every reader produces (road frame, metres, 10 Hz grid):
- speed along the road (median, 10th / 90th percentile, share below 5 m/s) from centred differences;
- lane changes per vehicle-minute (a change of the lane number along a track);
- the two-point constant-velocity error at 1..5 s: the velocity from the positions 0.2 s apart, extrapolated
  (the package's "CV (last 2 points)"), RMSE and its lateral part, over every track point with 5 s of future;
- time headway to the leader in the same lane (median; only where the leader is in the recording).
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from gstcn.data.sources import load_tracks


def stats(df) -> dict:
    df = df.sort_values(["recording", "vehicle_id", "frame"], kind="stable")
    key = df["recording"].astype(str) + ":" + df["vehicle_id"].astype(str)
    tid = key.factorize()[0]
    frame = df["frame"].to_numpy()
    xy = df[["lon", "lat"]].to_numpy(float)
    lane = df["lane"].to_numpy()
    n = len(df)
    same = lambda k: (np.arange(n) + k < n) & (np.roll(tid, -k) == tid) & (np.roll(frame, -k) == frame + k)
    # speed: centred difference over +-1 frame
    ok = same(1) & same(-1)
    v = (np.roll(xy[:, 0], -1) - np.roll(xy[:, 0], 1)) / 0.2
    v = v[ok]
    lc = same(1) & (np.roll(lane, -1) != lane)
    minutes = ok.sum() / 600.0
    out = {"rows": n, "tracks": int(tid.max() + 1),
           "speed_median": float(np.median(v)), "speed_p10": float(np.percentile(v, 10)),
           "speed_p90": float(np.percentile(v, 90)), "share_below_5mps": float((v < 5).mean()),
           "lane_changes_per_vehicle_minute": float(lc.sum() / max(minutes, 1e-9))}
    # two-point CV from (t - 0.2 s, t) to t + h
    prev_ok = same(-2)
    rmse, lat = [], []
    for h in (10, 20, 30, 40, 50):
        m = prev_ok & same(h)
        vel = (xy - np.roll(xy, 2, axis=0)) / 0.2
        pred = xy + vel * (h / 10.0)
        err = np.roll(xy, -h, axis=0) - pred
        rmse.append(float(np.sqrt((err[m] ** 2).sum(1).mean())))
        lat.append(float(np.sqrt((err[m, 1] ** 2).mean())))
    out["cv_rmse_1_5s"] = [round(r, 3) for r in rmse]
    out["cv_rmse_lateral_1_5s"] = [round(r, 3) for r in lat]
    # time headway: the nearest vehicle ahead in the same lane at the same frame
    heads = []
    for (_, _, _), g in df.groupby(["recording", "frame", "lane"], sort=False):
        if len(g) < 2:
            continue
        lon = np.sort(g["lon"].to_numpy(float))
        gap = np.diff(lon)
        heads.append(gap)
    gaps = np.concatenate(heads) if heads else np.array([np.nan])
    out["gap_median_m"] = float(np.median(gaps))
    out["time_headway_median_s"] = float(np.median(gaps) / max(np.median(v), 0.1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="+")
    a = ap.parse_args()
    tr = load_tracks(a.paths)
    print(json.dumps(stats(tr.df), indent=1))


if __name__ == "__main__":
    main()
