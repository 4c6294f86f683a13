"""The one tracks table every source adapter produces, and the transform back to the source.

Road frame (used everywhere after the readers):
  lon: longitudinal position of the vehicle CENTRE along the direction of travel, metres
  lat: lateral position, metres, increasing to the RIGHT of the direction of travel
       (the NGSIM Local_X convention: distance from the left road edge)
  lane: 1 = leftmost lane, 0 = unknown
  frame: integer frame at 10 Hz (frame * 0.1 s = time in the recording)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ..errors import DataError

FEET = 0.3048  # metres per foot
FRAME_DT = 0.1  # seconds per frame of the tracks table: every source is brought to this 10 Hz grid

# How a reader with lane geometry (CommonRoad) numbers lanes; the first is the default everywhere
# (``gstcn prepare --lanes``, ``load_tracks``, replay): data/commonroad.py says what each does.
LANE_NUMBERINGS = ("geometry", "lanelets")
# CommonRoad road frames, the default first: lon/lat along the longest lane (frenet), along the lane the
# others run parallel to (frenet-parallel; not the default: docs/results/frame-reference), or one rotation (rigid)
ROAD_FRAMES = ("frenet", "frenet-parallel", "rigid")
TRACK_COLUMNS = ["recording", "vehicle_id", "frame", "lon", "lat", "lane", "length", "width", "vclass"]


@dataclass
class SourceTransform:
    """Affine map between a source's own coordinates and the road frame.

    road = matrix @ source + offset          (source in source units, road in metres)
    If ``front_bumper`` is true the source positions are the FRONT bumper (NGSIM Local_Y);
    the road frame stores centres, so half the vehicle length is added back on the way out.
    """

    matrix: np.ndarray  # 2x2, source units -> metres, includes rotation / axis swap / flip
    offset: np.ndarray  # 2, metres
    front_bumper: bool = False
    units: str = "m"
    axes: tuple[str, str] = ("x", "y")  # names of the source's coordinate columns
    kind = "rigid"  # (a class attribute: the other kind is data/frenet.FrenetTransform)

    def same_as(self, other) -> bool:
        return isinstance(other, SourceTransform) and np.allclose(self.matrix, other.matrix, atol=1e-9) and \
            np.allclose(self.offset, other.offset, atol=1e-6) and self.front_bumper == other.front_bumper and \
            self.units == other.units

    def to_dict(self) -> dict:
        return {"kind": self.kind,
            "matrix": np.asarray(self.matrix, float).tolist(),
            "offset": np.asarray(self.offset, float).tolist(),
            "front_bumper": self.front_bumper,
            "units": self.units,
            "axes": list(self.axes),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SourceTransform":
        return cls(np.asarray(d["matrix"], float), np.asarray(d["offset"], float),
                   bool(d["front_bumper"]), d["units"], tuple(d["axes"]))

    def source_to_road(self, xy: np.ndarray, length: np.ndarray | float = 0.0) -> np.ndarray:
        road = np.asarray(xy, float) @ self.matrix.T + self.offset
        if self.front_bumper:
            road = road.copy()
            road[..., 0] -= np.asarray(length, float) / 2.0
        return road

    def road_to_source(self, road: np.ndarray, length: np.ndarray | float = 0.0) -> np.ndarray:
        road = np.array(road, float, copy=True)
        if self.front_bumper:
            road[..., 0] += np.asarray(length, float) / 2.0
        inv = np.linalg.inv(self.matrix)
        return (road - self.offset) @ inv.T

    def cov_to_source(self, cov: np.ndarray, road: np.ndarray | None = None) -> np.ndarray:
        """Covariance matrices [..., 2, 2] in road metres -> source units (``road``, the means, is not needed:
        the map is linear)."""
        inv = np.linalg.inv(self.matrix)
        return inv @ np.asarray(cov, float) @ inv.T


def transform_from_dict(d: dict):
    """A stored road frame: rigid (``SourceTransform``) or lane-aligned (``frenet.FrenetTransform``)."""
    if d.get("kind", "rigid") == "frenet":
        from .frenet import FrenetTransform

        return FrenetTransform.from_dict(d)
    return SourceTransform.from_dict(d)


START_TOLERANCE_MS = 1000  # recording start times closer than this are one recording (NGSIM's are minutes apart)


@dataclass
class Tracks:
    """All trajectories of one data set: a DataFrame with TRACK_COLUMNS plus per-recording transforms."""

    df: pd.DataFrame
    transforms: dict[str, SourceTransform] = field(default_factory=dict)
    source: str = ""
    report: dict = field(default_factory=dict)  # what the reader dropped / fixed, for the summary
    sites: dict[str, str] = field(default_factory=dict)  # recording -> site (road section) it was recorded at
    # the reader's word that parts with the same recording name (consecutive files of one recording) are
    # pieces of one recording to be joined, not different recordings that happen to share a name
    stitchable: bool = False
    # recording -> its start time (ms since the epoch) where the reader knows one (NGSIM): parts of stitchable
    # readers whose starts are within START_TOLERANCE_MS are one recording, whatever their names say
    starts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self):
        missing = [c for c in TRACK_COLUMNS if c not in self.df.columns]
        if missing:
            raise ValueError(f"tracks table lacks columns {missing}")

    @property
    def recordings(self) -> list[str]:
        return sorted(self.df["recording"].unique().tolist())

    def __len__(self) -> int:
        return len(self.df)


def finalize_tracks(df: pd.DataFrame, name: str, report: dict) -> pd.DataFrame:
    """Sort, drop exact key duplicates (counted in ``report``) and fix dtypes."""
    if df.empty:
        raise DataError(f"{name}: no trajectory rows left to use")
    before = len(df)
    key = ["recording", "vehicle_id", "frame"]
    df = df.sort_values(key, kind="stable")
    dup = df.duplicated(key, keep="first")
    conflicting = 0
    if dup.any():
        # of the dropped rows, those that say something else than the kept one (another position): the
        # first in file order wins, which in an unsorted file is arbitrary, so they are counted apart
        kept = df.loc[~dup, key + ["lon", "lat"]].rename(columns={"lon": "lon_kept", "lat": "lat_kept"})
        other = df.loc[dup, key + ["lon", "lat"]].merge(kept, on=key, how="left")
        conflicting = int((np.hypot(other["lon"] - other["lon_kept"], other["lat"] - other["lat_kept"]) > 1e-6).sum())
        df = df[~dup]
    report["duplicate_rows_dropped"] = report.get("duplicate_rows_dropped", 0) + int(before - len(df))
    report["duplicate_rows_conflicting"] = report.get("duplicate_rows_conflicting", 0) + conflicting
    df = df.astype({"vehicle_id": np.int64, "frame": np.int64, "lon": np.float64, "lat": np.float64,
                    "lane": np.int16, "length": np.float32, "width": np.float32, "vclass": np.int8})
    df["recording"] = df["recording"].astype(str)
    df = df[TRACK_COLUMNS].reset_index(drop=True)
    check_direction_of_travel(df, name)
    return df


BACKWARD_M = 5.0  # a vehicle whose lon falls by more than this from its first point to its last drives backwards
MAX_BACKWARD_SHARE = 0.1  # of a recording's moving vehicles (a stopped one's tracker drift stays far below 5 m)
MIN_BACKWARD = 3  # vehicles: one or two in a small crop are a tracker's error, not oncoming traffic


def check_direction_of_travel(df: pd.DataFrame, name: str) -> None:
    """Every reader puts lon along the direction of travel; where more than a tenth of a recording's moving
    vehicles (and at least three) drive the other way, its road frame holds traffic of both directions
    (lanelets drawn against one carriageway's traffic, an arterial's two-way street), and oncoming vehicles
    would become neighbours in the same lanes: an error naming the file and recording, not scenes of it."""
    g = df.groupby(["recording", "vehicle_id"], sort=False)["lon"]
    net = (g.last() - g.first()).to_frame("net")
    moving = net[net["net"].abs() > BACKWARD_M]
    if moving.empty:
        return
    back = (moving["net"] < 0).groupby(level="recording")
    share, count, total = back.mean(), back.sum(), back.size()
    bad = share[(share > MAX_BACKWARD_SHARE) & (count >= MIN_BACKWARD)]
    if len(bad):
        rec = bad.index[0]
        raise DataError(f"{name}: recording {rec}: {int(count[rec])} of {int(total[rec])} moving vehicles "
                        f"({float(share[rec]):.0%}) drive "
                        f"against the road frame's direction (lon falls by more than {BACKWARD_M:g} m over their "
                        f"track): traffic of both directions in one frame, e.g. lanelets drawn against one "
                        f"carriageway's traffic or a two-way street; at most {MAX_BACKWARD_SHARE:.0%} is taken")


def to_frame_grid(vid: np.ndarray, step: np.ndarray, dt: float, xy: np.ndarray, name: str):
    """The one place a source's sampling is brought to the tracks' 10 Hz frames.

    vid [R], step [R] (the source's integer time steps of ``dt`` seconds), xy [R, 2] -> (vid, frame, xy,
    source row of each output row). A step that is a whole number of frames (0.1, 0.2 s: NGSIM, MONA's
    5 Hz) maps exactly (frame = step x dt / 0.1); a finer rate that divides 0.1 s (20, 50 Hz) keeps the
    samples on the grid; any other rate (25 Hz highD-style 0.04 s, or 0.3-0.5 s) is interpolated linearly
    onto the 10 Hz frames between each vehicle's consecutive samples (not across a hole in its track).
    Sources slower than 2 Hz are refused: they cannot feed the scenes' 5 Hz without inventing motion."""
    if not (dt > 0) or not np.isfinite(dt):
        raise DataError(f"{name}: time step {dt} s is not a positive number")
    if dt > 0.5 + 1e-9:
        raise DataError(f"{name}: time step {dt} s ({1 / dt:g} Hz) is too coarse to resample to 5 Hz scenes; "
                         f"sources need at least 2 Hz")
    ratio = dt / FRAME_DT
    if abs(ratio - round(ratio)) < 1e-9 and round(ratio) in (1, 2):  # 10 and 5 Hz land on the scenes' grid
        return vid, step.astype(np.int64) * int(round(ratio)), xy, np.arange(len(vid))
    inv = FRAME_DT / dt
    if abs(inv - round(inv)) < 1e-9:
        k = int(round(inv))
        keep = np.flatnonzero(step % k == 0)
        return vid[keep], (step[keep] // k).astype(np.int64), xy[keep], keep
    order = np.lexsort((step, vid))
    vid, step, xy = vid[order], step[order], xy[order]
    out_v, out_f, out_xy, out_src = [], [], [], []
    starts = np.flatnonzero(np.r_[True, vid[1:] != vid[:-1]])
    for s0, s1 in zip(starts, np.r_[starts[1:], len(vid)]):
        t = step[s0:s1] * dt
        frames = np.arange(np.ceil(t[0] / FRAME_DT - 1e-9), np.floor(t[-1] / FRAME_DT + 1e-9) + 1).astype(np.int64)
        tf = frames * FRAME_DT
        # only between consecutive samples: a frame inside a hole of the source track stays missing (masked,
        # or filled by clean's PCHIP where short), as at 10 Hz, instead of a straight line invented across it
        j = np.searchsorted(t, tf - 1e-9).clip(max=len(t) - 1)
        on = np.abs(t[j] - tf) < 1e-9
        ok = on | (t[j] - t[(j - 1).clip(min=0)] <= 1.5 * dt + 1e-9)
        frames, tf = frames[ok], tf[ok]
        if len(frames) == 0:
            continue
        out_v.append(np.full(len(frames), vid[s0]))
        out_f.append(frames)
        out_xy.append(np.stack([np.interp(tf, t, xy[s0:s1, 0]), np.interp(tf, t, xy[s0:s1, 1])], -1))
        out_src.append(order[s0 + np.searchsorted(t, tf - 1e-9).clip(max=s1 - s0 - 1)])
    if not out_v:
        raise DataError(f"{name}: no vehicle spans a whole 0.1 s at time step {dt} s")
    return np.concatenate(out_v), np.concatenate(out_f), np.concatenate(out_xy), np.concatenate(out_src)
