"""CommonRoad scenario adapter (commonroad-io): NGSIM US-101 scenes, MONA (Munich), any CommonRoad file.

CommonRoad positions are vehicle centres in metres, in a local frame that is generally rotated against
the road. Per file:
  * **Rate**: any time step is brought to the tracks' 10 Hz frames by ``tracks.to_frame_grid`` (0.1 s and
    MONA's 0.2 s exactly, 25 Hz by interpolation; slower than 2 Hz is refused).
  * **Directions of travel**: lanelets are joined into carriageways through same-direction adjacency and
    successor / predecessor links that carry on in one direction (``_continues``: not a U-turn);
    carriageways whose centre lines run against the largest one are the other direction of travel. Each
    direction of a file with both (MONA) is its own recording
    (``NAME#0`` along the largest carriageway, ``NAME#1`` against it), so vehicles of the other
    carriageway are never neighbours; a vehicle belongs to the carriageway of most of its points.
  * **Road frame** per recording (``road_frame``): ``frenet`` (default) lon = arc length along the centre
    line of the direction's longest lane, lat = signed offset to its right (``data/frenet.py``:
    lane-aligned on curved roads, exactly invertible); ``frenet-parallel`` the same along the lane the
    others run parallel to (the longest is often an auxiliary lane that bends against the mainline, and
    lane keepers there show metres of lateral motion; not the default: docs/results/frame-reference);
    ``rigid``: one rotation onto the direction's mean
    lane direction (lat drifts on curves: 10.8 m median for lane-keeping vehicles on MONA-East). All
    have lat = 0 on the leftmost lane boundary.
    Lanes (``lanes``): ``geometry`` (default since 2026-12-24) numbers every point by the lanelets' left
    bounds at its lon in the road frame (``_lanes_from_geometry``), which holds on networks whose lanelets
    lack neighbour links or overlap (MONA's); ``lanelets`` (the default before) numbers a lanelet 1 + its
    same-direction left neighbours (isolated ramp lanelets: the lane right of the rightmost).
  * **Consecutive files of one recording** (MONA's ``<site>-<n>_<a>_T-<b>``: global steps ending at b, vehicle
    ids persisting) are named alike and shifted onto the global time steps, and ``load_tracks`` joins them
    into one recording.
  * **Site**: the benchmark id's location (``USA_US101``, ``C-DEU_MONAEast``).
"""
from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import DataError
from ..spec import LANE_WIDTH
from .frenet import densify, lane_frame
from .tracks import LANE_NUMBERINGS, ROAD_FRAMES, SourceTransform, Tracks, finalize_tracks, to_frame_grid

MIN_LANE_WIDTH = 1.5  # m: where a lanelet is narrower it is no lane
SAME_BOUNDARY = 1.0  # m: lane boundaries closer than this at one lon are one (overlapping lanelets)

_NAME = re.compile(r"^(?P<site>.+?)-(?P<config>\d+)_(?P<a>\d+)_T-(?P<b>\d+)$")
_VCLASS = {"motorcycle": 1, "bicycle": 1, "truck": 3, "bus": 3}  # NGSIM v_Class: 1 motorcycle, 2 auto, 3 truck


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


def _lanes_from_geometry(lanelets: list, tf: SourceTransform, road: np.ndarray) -> np.ndarray:
    """Lane numbers (1 = leftmost) of road-frame points [P, 2] of one direction of travel from where the
    lanelets lie at each point's lon: 1 + the number of distinct lane boundaries left of the point, the
    leftmost not counted. A lanelet's boundaries at a point are its left bound and, where it is wider than
    a lane there, those of the round(width / LANE_WIDTH) equal lanes it spans (one narrower than
    ``MIN_LANE_WIDTH`` has none); bounds within ``SAME_BOUNDARY`` of each other (overlapping lanelets) are
    one. Unlike counting a lanelet's left neighbours, this holds where a network has lanelets without
    neighbour links along whole lanes or several lanelets over one point (MONA's automatically labelled
    ones: docs/results/README.md, "The vehicle order")."""
    bounds = []
    for ll in lanelets:
        left, right = (_lat_at(tf, b, road[:, 0]) for b in (ll.left_vertices, ll.right_vertices))
        width = right - left  # across the lanes at each point (vertex pairs need not face each other)
        n = np.where(width >= MIN_LANE_WIDTH, np.maximum(np.round(width / LANE_WIDTH), 1), 0)
        for k in range(int(np.nanmax(n, initial=0))):
            bounds.append(np.where(k < n, left + width * k / np.maximum(n, 1), np.nan))
    if not bounds:
        return np.zeros(len(road), np.int64)
    b = np.sort(np.stack(bounds, axis=1), axis=1)  # [P, boundaries], NaN (no lanelet at that lon) last
    distinct = np.isfinite(b)
    distinct[:, 1:] &= ~(np.diff(b, axis=1) <= SAME_BOUNDARY)
    lane = np.maximum((distinct & (b <= road[:, 1:2] + 1e-9)).sum(axis=1), 1)
    return np.where(distinct.any(axis=1), lane, 0).astype(np.int64)


def _lat_at(tf: SourceTransform, bound: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """A lanelet bound's lat in the road frame at each of ``lon`` (NaN beyond its ends)."""
    b = tf.source_to_road(densify(bound, 1.0))  # densified: the frame bends between far vertices
    b = b[np.argsort(b[:, 0], kind="stable")]
    return np.interp(lon, b[:, 0], b[:, 1], left=np.nan, right=np.nan)


def _road_direction(lanelets: list, disp: np.ndarray) -> tuple[float, float]:
    """Chord direction of the lanes: length-weighted mean of the lanelet centre-line segments, each
    oriented with the traffic. Isolated lanelets (ramps, no left/right neighbour) are left out so that
    they do not tilt the frame. A rigid rotation cannot straighten a curved road: on the curved US-101
    scenes lat drifts by a few metres over 200 m; lanes come from the lanelets, not from lat."""
    lls = [ll for ll in lanelets if ll.adj_left is not None or ll.adj_right is not None] or list(lanelets)
    segs = np.concatenate([np.diff(ll.center_vertices, axis=0) for ll in lls]) if lls else np.zeros((0, 2))
    if len(segs):
        segs = np.where(((segs @ disp) < 0)[:, None], -segs, segs)
    u = segs.sum(axis=0) if len(segs) and np.linalg.norm(segs.sum(axis=0)) > 1e-6 else disp
    u = u / np.linalg.norm(u)
    return float(u[0]), float(u[1])


def _heading(line: np.ndarray, end: bool) -> np.ndarray:
    d = line[-1] - line[-2] if end else line[1] - line[0]
    return d / max(float(np.linalg.norm(d)), 1e-12)


def _continues(a, b) -> bool:
    """Whether the link a -> b carries on in one direction of travel: b starts the way a ends, and neither
    turns back on itself (a U-turn connector does: its ends point opposite ways). A link between the two
    carriageways would otherwise join them into one direction, the oncoming traffic neighbours driving
    backwards."""
    ca, cb = a.center_vertices, b.center_vertices
    turns_back = any(float(_heading(c, False) @ _heading(c, True)) < 0 for c in (ca, cb))
    return not turns_back and float(_heading(ca, True) @ _heading(cb, False)) > 0


def _directions(lanelet_network) -> dict[int, int]:
    """{lanelet id: 0 (along the largest carriageway) or 1 (against it)}."""
    by_id = {ll.lanelet_id: ll for ll in lanelet_network.lanelets}
    parent = {k: k for k in by_id}

    def root(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    def join(a, b):
        if a in by_id and b in by_id:
            parent[root(a)] = root(b)
    for ll in by_id.values():
        if ll.adj_left is not None and ll.adj_left_same_direction:
            join(ll.lanelet_id, ll.adj_left)
        if ll.adj_right is not None and ll.adj_right_same_direction:
            join(ll.lanelet_id, ll.adj_right)
        for k in ll.successor:  # (every link is some lanelet's successor; predecessor lists say the same)
            if k in by_id and _continues(ll, by_id[k]):
                join(ll.lanelet_id, k)
        for k in ll.predecessor:
            if k in by_id and _continues(by_id[k], ll):
                join(ll.lanelet_id, k)
    comps: dict[int, list[int]] = {}
    for k in sorted(by_id):
        comps.setdefault(root(k), []).append(k)
    chord = {c: sum(np.diff(by_id[k].center_vertices, axis=0).sum(0) for k in ks) for c, ks in comps.items()}
    length = {c: sum(np.linalg.norm(np.diff(by_id[k].center_vertices, axis=0), axis=1).sum() for k in ks)
              for c, ks in comps.items()}
    main = max(comps, key=lambda c: (length[c], -min(comps[c])))
    return {k: int(np.dot(chord[c], chord[main]) < 0) for c, ks in comps.items() for k in ks}


def _global_steps(path: Path, steps: np.ndarray) -> tuple[str, str, int]:
    """(recording name, site, step offset): MONA-style consecutive files move onto the global steps."""
    m = _NAME.match(path.stem)
    if not m:
        return path.stem, path.stem, 0
    a, b, last = int(m["a"]), int(m["b"]), int(steps.max())
    # the name is the range of global steps the file's local steps 0.. stand for: a..b, but 0..b for a
    # recording's first file (named 1_T-79, its steps 0..79: the 2 such files among the 60 shared ones). The
    # offset comes from the name, so a file whose last few steps hold no vehicle (sparse traffic) keeps it;
    # the steps must lie in the range and fill at least three quarters of it, or the name is no such range
    # (two copies of one scenario named 1_T-200 and 3_T-200 would be joined 3 steps apart)
    offset = 0 if a == 1 else a
    if b > a and 0.75 * (b - offset) <= last <= b - offset:
        return f"{m['site']}-{m['config']}", m["site"], offset
    return path.stem, m["site"], 0


class _DeprecatedIntersections(logging.Filter):
    """commonroad-io logs a warning per intersection link of the 2020a format it maps to the new one (about
    750 lines for MONA-East's 30 files, printed before the summary); the mapping is right and nothing for the
    user to do, so those lines are dropped (intersections are not read here). Other warnings pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "is of deprecated format, thus mapped to" not in record.getMessage()


def read_commonroad(path: str | Path, road_frame: str = ROAD_FRAMES[0], lanes: str = LANE_NUMBERINGS[0]) -> Tracks:
    """Read one CommonRoad XML scenario file (see the module docstring)."""
    if road_frame not in ROAD_FRAMES:
        raise ValueError(f"unknown road frame {road_frame!r}; use {' or '.join(ROAD_FRAMES)}")
    if lanes not in LANE_NUMBERINGS:
        raise ValueError(f"unknown lane numbering {lanes!r}; use {' or '.join(LANE_NUMBERINGS)}")
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: file is empty")
    _check_numbers(path)
    quiet = _DeprecatedIntersections()
    reader_log = logging.getLogger("commonroad.common.reader.file_reader_xml")
    reader_log.addFilter(quiet)
    try:
        scenario, _ = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # commonroad raises many kinds; name the file
        raise DataError(f"{path}: not a readable CommonRoad scenario: {exc}") from exc
    finally:
        reader_log.removeFilter(quiet)
    net = scenario.lanelet_network
    if not net.lanelets:
        raise DataError(f"{path}: the scenario has no lanelets; the road frame and lanes come from them")
    for ll in net.lanelets:
        for side in ("left_vertices", "right_vertices", "center_vertices"):
            v = np.asarray(getattr(ll, side), float)
            if v.ndim != 2 or len(v) < 2 or not np.isfinite(v).all() or np.abs(v).max() > MAX_COORD_M:
                raise DataError(f"{path}: lanelet {ll.lanelet_id}: {side.split('_')[0]} bound has a point that "
                                f"is not a finite coordinate within {MAX_COORD_M:g} m, or fewer than 2 points")
    from commonroad.scenario.obstacle import ObstacleType as T

    # dynamic obstacles left out of the traffic: a pedestrian (inD-style data) is no member of freeway traffic
    not_vehicle_types = {T.PEDESTRIAN, T.TRAIN, T.BUILDING, T.PILLAR, T.MEDIAN_STRIP, T.ROAD_BOUNDARY,
                         T.CONSTRUCTION_ZONE}
    rows, not_vehicles = [], 0
    for obs in scenario.dynamic_obstacles:
        kind = str(obs.obstacle_type).split(".")[-1].lower()
        if obs.obstacle_type in not_vehicle_types:
            not_vehicles += 1
            continue
        states = [obs.initial_state]
        if obs.prediction is not None and hasattr(obs.prediction, "trajectory"):
            states += list(obs.prediction.trajectory.state_list)
        shape = obs.obstacle_shape
        length = float(getattr(shape, "length", 4.5))
        width = float(getattr(shape, "width", 1.8))
        if not (0 < length <= 100 and 0 < width <= 20):
            raise DataError(f"{path}: dynamic obstacle {obs.obstacle_id}: shape length {length:g} m / width "
                            f"{width:g} m is outside (0, 100] / (0, 20] m")
        vclass = _VCLASS.get(kind, 2)
        for s in states:
            rows.append((obs.obstacle_id, *_state_row(path, obs.obstacle_id, s), length, width, vclass))
    if not rows:
        left = f" ({not_vehicles} left out as no vehicles: pedestrians and the like)" if not_vehicles else ""
        raise DataError(f"{path}: scenario has no dynamic obstacles with trajectories{left}")
    arr = np.array(rows, dtype=float)
    step = arr[:, 1].astype(np.int64)
    base, site, offset = _global_steps(path, step)
    vid, frame, xy, src = to_frame_grid(arr[:, 0].astype(np.int64), step + offset, float(scenario.dt),
                                        arr[:, 2:4], str(path))
    attrs = arr[src, 4:7]

    # lanes and directions by lanelet membership of every point (one batched query)
    lane_of = _lane_numbers(net)
    direction_of = _directions(net)
    found = net.find_lanelet_by_position([p for p in xy])
    lane = np.array([lane_of.get(ids[0], 0) if len(ids) else 0 for ids in found], dtype=np.int64)
    on_lanelet = np.array([len(ids) > 0 for ids in found])
    if (~on_lanelet).mean() > MAX_OFF_MAP_SHARE:  # a map and trajectories that do not match: lanes all unknown
        raise DataError(f"{path}: {(~on_lanelet).mean():.0%} of the obstacles' points lie outside every lanelet "
                        f"(at most {MAX_OFF_MAP_SHARE:.0%} is taken): the trajectories and the lanelet network "
                        "do not match (another origin or offset?), so no point would have a lane")
    point_dir = np.array([direction_of[ids[0]] if len(ids) else -1 for ids in found])
    directions = sorted(set(direction_of.values()))
    vehicle_dir = _vehicle_directions(vid, frame, xy, point_dir, net, direction_of)

    parts, transforms, sites = [], {}, {}
    for d in directions:
        sel = vehicle_dir == d
        if not sel.any():
            continue
        rec = base if len(directions) == 1 else f"{base}#{d}"
        lls = [ll for ll in net.lanelets if direction_of[ll.lanelet_id] == d]
        if road_frame != "rigid":
            try:
                tf = lane_frame(lls, _left_edges(lls), "parallel" if road_frame == "frenet-parallel" else "longest")
            except ValueError as exc:
                raise DataError(f"{path}: no lane-aligned road frame along the lanelets of direction {d}: "
                                f"{exc}") from None
        else:
            tf = _frame_for(lls, vid[sel], frame[sel], xy[sel], path)
        road = tf.source_to_road(xy[sel])
        lane_d = lane[sel]
        if lanes == "geometry":  # points off every lanelet stay unknown (0), as with the lanelets' numbers
            lane_d = np.where(on_lanelet[sel], _lanes_from_geometry(lls, tf, road), 0)
        parts.append(pd.DataFrame({"recording": rec, "vehicle_id": vid[sel], "frame": frame[sel], "lon": road[:, 0],
                                   "lat": road[:, 1], "lane": lane_d, "length": attrs[sel, 0],
                                   "width": attrs[sel, 1], "vclass": attrs[sel, 2].astype(np.int64)}))
        transforms[rec], sites[rec] = tf, site
    df = pd.concat(parts, ignore_index=True)
    report = {"layout": "commonroad", "rows_read": int(len(arr)), "points_outside_lanelets": int((~on_lanelet).sum()),
              "source_time_step_s": float(scenario.dt), "obstacles_not_vehicles_left_out": not_vehicles}
    df = finalize_tracks(df, str(path), report)
    return Tracks(df, transforms, source=f"commonroad:{path}", report=report, sites=sites,
                  stitchable=base != path.stem)


MAX_OFF_MAP_SHARE = 0.5  # of a file's points outside every lanelet (the shared files: at most 0.85%)
MAX_COORD_M = 1e5  # |x|, |y| of any point in a scenario's local frame (100 km); beyond is a corrupt number
MAX_TIME_STEP = 10**8  # time steps (~116 days at 0.1 s)


def _state_row(path: Path, oid, s) -> tuple[int, float, float]:
    """(time step, x, y) of one state, checked: a state without a point position or an integer time step,
    or with a non-finite or far-off position, is an error naming the obstacle and the time step."""
    t = getattr(s, "time_step", None)
    if not isinstance(t, (int, np.integer)) or not 0 <= t <= MAX_TIME_STEP:
        raise DataError(f"{path}: dynamic obstacle {oid}: time step {t!r} is not a whole number in 0..{MAX_TIME_STEP}")
    p = getattr(s, "position", None)
    try:
        xy = np.asarray(p, float).reshape(-1)
    except (TypeError, ValueError):
        xy = np.zeros(0)
    if xy.shape != (2,):
        raise DataError(f"{path}: dynamic obstacle {oid}, time step {t}: the state has no point position "
                        f"(position = {type(p).__name__})")
    if not np.isfinite(xy).all() or np.abs(xy).max() > MAX_COORD_M:
        raise DataError(f"{path}: dynamic obstacle {oid}, time step {t}: position {xy.tolist()} is not a finite "
                        f"coordinate within {MAX_COORD_M:g} m")
    return int(t), float(xy[0]), float(xy[1])


_NUMBER_TAGS = {"x", "y", "exact", "intervalStart", "intervalEnd", "length", "width", "radius"}


def _check_numbers(path: Path) -> None:
    """Every number of the file, before commonroad-io reads it: a value that is not a finite number is an
    error naming the element (obstacle or lanelet id, the path of tags to it), where commonroad-io would say
    only "could not convert string to float"; time steps must be whole numbers. Orientations must be sane
    angles: commonroad-io normalises them by repeated subtraction, and a value like 1e20 never finishes."""
    import xml.etree.ElementTree as ET

    stack: list[str] = []
    try:
        for event, el in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                stack.append(f"{el.tag} {el.get('id')}" if el.get("id") else el.tag)
                continue
            stack.pop()
            if el.tag not in _NUMBER_TAGS or len(el):
                continue
            where = " / ".join(stack[1:] + [el.tag])
            text = (el.text or "").strip()
            try:
                x = float(text)
            except ValueError:
                raise DataError(f"{path}: {where} = {text!r} is not a number") from None
            if not np.isfinite(x):
                raise DataError(f"{path}: {where} = {text!r} is not finite")
            parent = stack[-1] if stack else ""
            if parent == "time" and (not x.is_integer() or not 0 <= x <= MAX_TIME_STEP):
                raise DataError(f"{path}: {where} = {text!r}: a time step is a whole number in 0..{MAX_TIME_STEP}")
            if parent == "orientation" and abs(x) > 1e3:
                raise DataError(f"{path}: {where} = {text!r} is not a sane angle (|angle| <= 1000 rad)")
            el.clear()
    except ET.ParseError as exc:
        raise DataError(f"{path}: not a readable CommonRoad scenario: {exc}") from None


def _left_edges(lanelets) -> list:
    """Left bounds of the leftmost lanelets of a direction (no same-direction left neighbour), without the
    isolated ramp lanelets where there are others: where the road ends raggedly the edge would jump to
    whatever lane reaches furthest."""
    left = [ll for ll in lanelets if ll.adj_left is None or not ll.adj_left_same_direction]
    chained = [ll for ll in left if ll.adj_left is not None or ll.adj_right is not None]
    return [ll.left_vertices for ll in (chained or left or lanelets)]


def _vehicle_directions(vid, frame, xy, point_dir, net, direction_of) -> np.ndarray:
    """Per point: the direction of its vehicle (the carriageway of most of its points; a vehicle never on a
    lanelet takes the direction whose lanes its displacement follows best)."""
    out = np.zeros(len(vid), np.int64)
    dirs = sorted(set(direction_of.values()))
    if len(dirs) == 1:
        return out + dirs[0]
    chord = {d: sum(np.diff(ll.center_vertices, axis=0).sum(0) for ll in net.lanelets
                    if direction_of[ll.lanelet_id] == d) for d in dirs}
    for v in np.unique(vid):
        sel = np.flatnonzero(vid == v)
        counts = np.bincount(point_dir[sel][point_dir[sel] >= 0], minlength=len(dirs))
        if counts.sum():
            out[sel] = int(np.argmax(counts))
        else:
            o = sel[np.argsort(frame[sel])]
            disp = xy[o[-1]] - xy[o[0]]
            out[sel] = max(dirs, key=lambda d: float(np.dot(disp, chord[d])))
    return out


def _frame_for(lanelets, vid, frame, xy, path) -> SourceTransform:
    """Rigid road frame of one direction: lon along its lanes, lat to the right, 0 on the leftmost boundary."""
    order = np.lexsort((frame, vid))
    xs, vs = xy[order], vid[order]
    first = np.r_[True, vs[1:] != vs[:-1]]
    last = np.r_[vs[1:] != vs[:-1], True]
    disp = (xs[last] - xs[first]).sum(axis=0)
    if np.linalg.norm(disp) < 1e-6:
        raise DataError(f"{path}: vehicles do not move; cannot determine the direction of travel")
    c, s = _road_direction(lanelets, disp)
    matrix = np.array([[c, s], [s, -c]])  # lon along travel, lat to the right
    bounds = np.concatenate([ll.left_vertices for ll in lanelets] + [ll.right_vertices for ll in lanelets])
    lat_min = (bounds @ matrix.T)[:, 1].min()
    return SourceTransform(matrix, np.array([0.0, -lat_min]), front_bumper=False, units="m", axes=("x", "y"))
