"""Preprocessing as the paper describes: remove physically implausible points, fill gaps by PCHIP.

A point is implausible when it makes an isolated spike:
  * speed: the steps into AND out of it both exceed ``max_speed`` (or the one step at a track end does), or
  * acceleration: the second difference of position at that point exceeds ``max_accel`` and is the
    largest among its neighbours (a single bad point raises the second difference at three points; the
    middle one is the culprit).
Detection repeats until nothing more is flagged (at most ``max_passes`` passes).
Gaps of up to ``max_gap`` seconds inside a track (missing samples, including removed points) are filled
by cubic Hermite interpolation (scipy.interpolate.PchipInterpolator) on lon and lat separately; longer
gaps stay missing and show up as masks in the scenes. "Missing" is at the recording's own sampling
(``native_step``: 1 frame for 10 Hz NGSIM, 2 for MONA's 5 Hz), so a 5 Hz source is not filled up to 10 Hz.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from scipy.interpolate import PchipInterpolator

from ..errors import ConfigError
from .tracks import FRAME_DT, TRACK_COLUMNS, Tracks

MAX_PLAUSIBLE_SPEED = 50.0  # m/s (180 km/h): faster between two points of one track is a jump, not motion


@dataclass
class CleanConfig:
    max_speed: float = MAX_PLAUSIBLE_SPEED  # an isolated point this fast in and out is removed
    max_accel: float = 30.0  # m/s^2 on the 10 Hz second difference; raw NGSIM jitter stays below it
    max_gap: float = 1.0  # s: longest gap filled by interpolation
    max_passes: int = 3

    def __post_init__(self):
        for name, option in {"max_speed": "--max-speed", "max_accel": "--max-accel", "max_gap": "--max-gap"}.items():
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0 or (v == 0 and name != "max_gap"):
                raise ConfigError(f"{option} ({name}) must be a {'non-negative' if name == 'max_gap' else 'positive'} "
                                  f"number, got {v!r}")
        if not isinstance(self.max_passes, int) or self.max_passes < 1:
            raise ConfigError(f"max_passes must be a whole number >= 1, got {self.max_passes!r}")


def native_step(rec: np.ndarray, vid: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Per row: its recording's sampling in frames (the most common step between a vehicle's rows)."""
    out = np.ones(len(rec), np.int64)
    d = frame[1:] - frame[:-1]
    sel = (vid[1:] == vid[:-1]) & (rec[1:] == rec[:-1]) & (d > 0)
    if not sel.any():
        return out
    pairs, counts = np.unique(np.stack([rec[1:][sel], d[sel]], -1), axis=0, return_counts=True)
    # per recording the most common step, the smallest one among equally common steps
    best = pairs[np.lexsort((pairs[:, 1], -counts, pairs[:, 0]))]
    best = best[np.r_[True, best[1:, 0] != best[:-1, 0]]]  # first row per recording
    k = np.searchsorted(best[:, 0], rec)
    hit = (k < len(best)) & (best[k.clip(max=len(best) - 1), 0] == rec)
    out[hit] = best[k[hit], 1]
    return out


def _flag_implausible(vid: np.ndarray, frame: np.ndarray, xy: np.ndarray, cfg: CleanConfig,
                      step: np.ndarray | None = None) -> np.ndarray:
    n = len(vid)
    step_f = np.ones(n, np.int64) if step is None else step
    bad = np.zeros(n, bool)
    if n < 2:
        return bad
    same = vid[1:] == vid[:-1]
    dt = (frame[1:] - frame[:-1]) * FRAME_DT
    step = np.linalg.norm(xy[1:] - xy[:-1], axis=1)
    fast = same & (step > cfg.max_speed * np.maximum(dt, FRAME_DT))
    has_prev = np.r_[False, same]
    has_next = np.r_[same, False]
    fast_in = np.r_[False, fast]
    fast_out = np.r_[fast, False]
    bad |= fast_in & (fast_out | ~has_next)
    bad |= fast_out & ~has_prev
    # acceleration spikes, only where both neighbours are the adjacent samples
    if n >= 3:
        cons = same & (frame[1:] - frame[:-1] == step_f[1:])
        mid = np.r_[False, cons[:-1] & cons[1:], False]
        acc = np.zeros(n)
        i = np.flatnonzero(mid)
        acc[i] = np.linalg.norm(xy[i + 1] - 2 * xy[i] + xy[i - 1], axis=1) / (step_f[i] * FRAME_DT) ** 2
        prev_acc = np.r_[0.0, acc[:-1]] * has_prev
        next_acc = np.r_[acc[1:], 0.0] * has_next
        bad |= (acc > cfg.max_accel) & (acc >= prev_acc) & (acc >= next_acc)
    return bad


def remove_implausible(df: pd.DataFrame, cfg: CleanConfig) -> tuple[pd.DataFrame, int]:
    removed = 0
    for _ in range(cfg.max_passes):
        rec = df["recording"].astype("category").cat.codes.to_numpy().astype(np.int64)
        key = rec * (1 << 40) + df["vehicle_id"].to_numpy(np.int64)
        frame = df["frame"].to_numpy()
        step = native_step(rec, key, frame)
        bad = _flag_implausible(key, frame, df[["lon", "lat"]].to_numpy(), cfg, step)
        if not bad.any():
            break
        removed += int(bad.sum())
        df = df[~bad].reset_index(drop=True)
    return df, removed


def fill_gaps(df: pd.DataFrame, max_gap_frames: int) -> tuple[pd.DataFrame, int, int]:
    """Insert PCHIP-interpolated rows for every missing sample (at the recording's own sampling) inside
    gaps of <= max_gap_frames.

    Returns (table, filled points, points left missing in longer gaps). Existing rows are never changed.
    """
    rec = df["recording"].to_numpy()
    vid = df["vehicle_id"].to_numpy()
    frame = df["frame"].to_numpy()
    native = native_step(pd.Categorical(rec).codes.astype(np.int64), vid, frame)[1:]
    same = (vid[1:] == vid[:-1]) & (rec[1:] == rec[:-1])
    span = frame[1:] - frame[:-1]
    gap = span // native - 1  # missing samples between two rows
    fillable = same & (gap >= 1) & (span - native <= max_gap_frames)
    unfilled = int(gap[same & (gap >= 1) & (span - native > max_gap_frames)].sum())
    if not fillable.any():
        return df, 0, unfilled
    # vehicle boundaries of the tracks that need filling
    starts = np.flatnonzero(np.r_[True, ~same])
    ends = np.r_[starts[1:], len(df)]
    gap_rows = np.flatnonzero(fillable)  # gap between row g and g+1
    track_of_gap = np.searchsorted(starts, gap_rows, side="right") - 1
    new = []
    lon, lat = df["lon"].to_numpy(), df["lat"].to_numpy()
    for t in np.unique(track_of_gap):
        s, e = starts[t], ends[t]
        f = frame[s:e]
        gi = gap_rows[track_of_gap == t]
        missing = np.concatenate([np.arange(frame[g] + native[g], frame[g + 1], native[g]) for g in gi])
        if e - s >= 2:
            plon = PchipInterpolator(f, lon[s:e])(missing)
            plat = PchipInterpolator(f, lat[s:e])(missing)
        else:  # cannot happen (a gap needs two rows), kept for safety
            continue
        # lane, size, class from the last row before each missing frame
        src = s + np.searchsorted(f, missing, side="right") - 1
        block = df.iloc[src].copy()
        block["frame"] = missing
        block["lon"] = plon
        block["lat"] = plat
        new.append(block)
    filled = pd.concat(new, ignore_index=True)
    out = pd.concat([df, filled], ignore_index=True)
    out = out.sort_values(["recording", "vehicle_id", "frame"], kind="stable").reset_index(drop=True)
    return out[TRACK_COLUMNS], len(filled), unfilled


def clean_tracks(tracks: Tracks, cfg: CleanConfig | None = None) -> Tracks:
    cfg = cfg or CleanConfig()
    df, removed = remove_implausible(tracks.df, cfg)
    df, filled, unfilled = fill_gaps(df, int(round(cfg.max_gap / FRAME_DT)))
    report = dict(tracks.report)
    report.update({"points_removed_implausible": removed, "points_filled_pchip": filled,
                   "points_missing_in_long_gaps": unfilled})
    return replace(tracks, df=df, report=report)
