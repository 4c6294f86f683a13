"""CommonRoad scenario adapter (commonroad-io).

CommonRoad positions are vehicle centres in metres, in a local frame that is generally rotated against
the road. Each scenario becomes one recording; its road frame is found from the vehicles' own mean
direction of travel (lon) and the right-hand normal (lat), with lat = 0 on the leftmost lane boundary.
Lane numbers come from the lanelet network: 1 + the number of same-direction left neighbours.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .tracks import SourceTransform, Tracks, finalize_tracks


def _lane_numbers(lanelet_network) -> dict[int, int]:
    lanes = {}
    by_id = {ll.lanelet_id: ll for ll in lanelet_network.lanelets}
    for lid, ll in by_id.items():
        k, cur, seen = 1, ll, {lid}
        while cur.adj_left is not None and cur.adj_left_same_direction and cur.adj_left in by_id \
                and cur.adj_left not in seen:
            seen.add(cur.adj_left)
            cur = by_id[cur.adj_left]
            k += 1
        lanes[lid] = k
    isolated = [lid for lid, ll in by_id.items() if ll.adj_left is None and ll.adj_right is None]
    chained = [v for k, v in lanes.items() if k not in isolated]
    for lid in isolated:  # on-/off-ramp lanelets: numbered as the auxiliary lane to the right
        lanes[lid] = (max(chained) + 1) if chained else 0
    return lanes


def _road_direction(lanelet_network, disp: np.ndarray) -> tuple[float, float]:
    """Chord direction of the lanes: length-weighted mean of the lanelet centre-line segments, each
    oriented with the traffic. Isolated lanelets (ramps, no left/right neighbour) are left out so that
    they do not tilt the frame. A rigid rotation cannot straighten a curved road: on the curved US-101
    scenes lat drifts by a few metres over 200 m; lanes come from the lanelets, not from lat."""
    lls = [ll for ll in lanelet_network.lanelets if ll.adj_left is not None or ll.adj_right is not None] \
        or list(lanelet_network.lanelets)
    segs = np.concatenate([np.diff(ll.center_vertices, axis=0) for ll in lls]) if lls else np.zeros((0, 2))
    if len(segs):
        segs = np.where(((segs @ disp) < 0)[:, None], -segs, segs)
    u = segs.sum(axis=0) if len(segs) and np.linalg.norm(segs.sum(axis=0)) > 1e-6 else disp
    u = u / np.linalg.norm(u)
    return float(u[0]), float(u[1])


def read_commonroad(path: str | Path) -> Tracks:
    """Read one CommonRoad XML scenario file."""
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: file is empty")
    try:
        scenario, _ = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # commonroad raises many kinds; name the file
        raise ValueError(f"{path}: not a readable CommonRoad scenario: {exc}") from exc
    dt = float(scenario.dt)
    if abs(dt - 0.1) > 1e-6:
        raise ValueError(f"{path}: time step {dt} s; only 10 Hz (0.1 s) scenarios are supported")
    rows = []
    for obs in scenario.dynamic_obstacles:
        states = [obs.initial_state]
        if obs.prediction is not None and hasattr(obs.prediction, "trajectory"):
            states += list(obs.prediction.trajectory.state_list)
        shape = obs.obstacle_shape
        length = float(getattr(shape, "length", 4.5))
        width = float(getattr(shape, "width", 1.8))
        vclass = 3 if "truck" in str(obs.obstacle_type).lower() or "bus" in str(obs.obstacle_type).lower() else 2
        for s in states:
            rows.append((obs.obstacle_id, int(s.time_step), float(s.position[0]), float(s.position[1]),
                         length, width, vclass))
    if not rows:
        raise ValueError(f"{path}: scenario has no dynamic obstacles with trajectories")
    arr = np.array(rows, dtype=float)
    vid, frame, xy = arr[:, 0].astype(np.int64), arr[:, 1].astype(np.int64), arr[:, 2:4]

    # lanes by lanelet membership of every point (batched query)
    lane_of = _lane_numbers(scenario.lanelet_network)
    found = scenario.lanelet_network.find_lanelet_by_position([p for p in xy])
    lane = np.array([lane_of.get(ids[0], 0) if len(ids) else 0 for ids in found], dtype=np.int64)

    # road direction: the sum of the lanelet centre-line segments oriented with the traffic (a length-weighted
    # mean direction; isolated ramp lanelets are left out, see _road_direction), signed to agree with the
    # vehicles' summed displacement
    order = np.lexsort((frame, vid))
    xs, vs = xy[order], vid[order]
    first = np.r_[True, vs[1:] != vs[:-1]]
    last = np.r_[vs[1:] != vs[:-1], True]
    disp = (xs[last] - xs[first]).sum(axis=0)
    if np.linalg.norm(disp) < 1e-6:
        raise ValueError(f"{path}: vehicles do not move; cannot determine the direction of travel")
    c, s = _road_direction(scenario.lanelet_network, disp)
    matrix = np.array([[c, s], [s, -c]])  # lon along travel, lat to the right
    bounds = np.concatenate([ll.left_vertices for ll in scenario.lanelet_network.lanelets]
                            + [ll.right_vertices for ll in scenario.lanelet_network.lanelets]) \
        if scenario.lanelet_network.lanelets else xy
    lat_min = (bounds @ matrix.T)[:, 1].min()
    offset = np.array([0.0, -lat_min])
    tf = SourceTransform(matrix, offset, front_bumper=False, units="m", axes=("x", "y"))
    road = tf.source_to_road(xy)
    rec = path.stem
    df = pd.DataFrame({"recording": rec, "vehicle_id": vid, "frame": frame, "lon": road[:, 0], "lat": road[:, 1],
                       "lane": lane, "length": arr[:, 4], "width": arr[:, 5], "vclass": arr[:, 6].astype(np.int64)})
    report = {"layout": "commonroad", "rows_read": int(len(df)), "points_outside_lanelets": int((lane == 0).sum())}
    df = finalize_tracks(df, str(path), report)
    return Tracks(df, {rec: tf}, source=f"commonroad:{path}", report=report)
