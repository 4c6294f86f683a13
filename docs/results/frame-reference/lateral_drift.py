"""How lane-aligned each CommonRoad road frame is, per file and direction of travel, for ``--road-frame
frenet`` (along the longest lane, the default) and ``frenet-parallel`` (along the lane the others run
parallel to):

- the lanelet bounds' ``frenet.misalignment`` (mean |d lat / d lon| along them, in per mille; ~0 where the
  lanes run beside the reference line), and
- the lane keepers' lateral motion: the median and mean lat range (max - min, m) over each 8 s window
  (a scene's history and future) in which a vehicle's lane number stays one (per file: MONA's files are 8 s
  long, so they hold one window per vehicle at most).

    python docs/results/frame-reference/lateral_drift.py ../shared/data/ngsim-us101-commonroad \
        ../shared/data/mona-munich-commonroad/east ../shared/data/mona-munich-commonroad/merge
"""
import sys
from pathlib import Path

import numpy as np
from commonroad.common.file_reader import CommonRoadFileReader

from gstcn.data.commonroad import _directions, read_commonroad
from gstcn.data.frenet import misalignment

WINDOW = 80  # frames (10 Hz): 8 s
FRAMES = ("frenet", "frenet-parallel")


def keeper_ranges(df) -> np.ndarray:
    """The lat range of every vehicle over each 8 s window of its track in which its lane number stays one."""
    out = []
    for _, v in df.groupby("vehicle_id"):
        v = v.sort_values("frame")
        lat, lane = v.lat.to_numpy(), v.lane.to_numpy()
        for i in range(0, len(lat) - WINDOW + 1, WINDOW):
            if lane[i] > 0 and (lane[i:i + WINDOW] == lane[i]).all():
                out.append(np.ptp(lat[i:i + WINDOW]))
    return np.array(out)


def main(folders):
    files = sorted(f for d in folders for f in Path(d).glob("*.xml"))
    print(f"{'file':40s} dir | misalignment (per mille): longest parallel | lane keepers' lat range per 8 s (m), "
          f"median: longest parallel, mean: longest parallel (windows)")
    pooled = {r: [] for r in FRAMES}
    for f in files:
        net = CommonRoadFileReader(str(f)).open()[0].lanelet_network
        d_of = _directions(net)
        tracks = {r: read_commonroad(f, road_frame=r) for r in FRAMES}
        for rec in sorted(tracks["frenet"].transforms):
            d = int(rec.split("#")[1]) if "#" in rec else None  # a file with both directions: NAME#d
            lls = [ll for ll in net.lanelets if d is None or d_of[ll.lanelet_id] == d]
            mis = [1e3 * misalignment(tracks[r].transforms[rec], lls) for r in FRAMES]
            kr = [keeper_ranges(tracks[r].df[tracks[r].df.recording == rec]) for r in FRAMES]
            for r, x in zip(FRAMES, kr):
                pooled[r].append(x)
            stat = " ".join(f"{fn(x):5.2f}" if len(x) else "    -" for fn in (np.median, np.mean) for x in kr)
            print(f"{f.name:40s} {d or 0:3d} | {mis[0]:6.1f} {mis[1]:6.1f} | {stat} ({len(kr[1])})")
    for r in FRAMES:
        x = np.concatenate(pooled[r])
        print(f"all files, {r}: lane keepers' lat range per 8 s median {np.median(x):.2f} m, mean {x.mean():.2f} m, "
              f"90th percentile {np.percentile(x, 90):.2f} m ({len(x)} windows)")


if __name__ == "__main__":
    main(sys.argv[1:])
