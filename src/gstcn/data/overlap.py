"""Recordings that hold the same vehicle-moments: find them, and group them so a split cannot leak.

Several input files can hold the same vehicles at the same moments (the CommonRoad NGSIM US-101 scenes are
crops of one recording that overlap for seconds, each in its own local frame and with its own time origin;
or the same NGSIM file given twice). Treating each file as its own block of time then puts the same
vehicle-moments into train and test.

A **link** between recordings A and B is a time offset d (10 Hz frames, frame_A = frame_B + d) and a
translation T of the source coordinates (source_A = source_B + T) under which at least ``min_vehicles``
vehicles with the same id move identically: ``min_run`` or more of their 10 Hz steps are equal to
``tol`` metres. (Steps, not positions, are compared, so any translation is found; frames that differ by a
rotation are not linked.) Candidate matches come from one hash join on (vehicle id, quantised step), so the
search costs about as much as reading the rows. Linked recordings form a **group** with one time axis
(each recording's frames shifted by its offset); ``data/scenes.assign_splits`` cuts groups, not files,
into time blocks, and keys the vehicle split by (group, vehicle id).

Two linked files that hold the same vehicle at the same moment at different positions contradict each
other: that is an error naming both files, the vehicle and the frame.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from ..errors import DataError
from .tracks import FEET, Tracks


@dataclass
class Link:
    a: str  # recording names
    b: str
    frame_offset: int  # frame in a = frame in b + frame_offset (10 Hz frames)
    translation: tuple[float, float]  # source coordinates of a = those of b + translation
    vehicles: int  # vehicles that move identically in both
    steps: int  # identical steps found

    def to_dict(self) -> dict:
        return asdict(self)


def _source_metres(tracks: Tracks, rec: str, road: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Road-frame positions of recording ``rec`` in its source coordinates, in metres (NGSIM's feet
    converted), where files of one recording differ by a translation only."""
    tf = tracks.transforms.get(rec)
    if tf is None:
        return road
    return tf.road_to_source(road, length) * (FEET if tf.units == "ft" else 1.0)


def _steps(tracks: Tracks, tol: float, min_step: float) -> pd.DataFrame:
    """Per recording, vehicle and frame: the source-frame position and the step from the previous frame,
    quantised to ``tol`` (rows with a step shorter than ``min_step`` are dropped: standing vehicles would
    match everywhere)."""
    from .clean import native_step

    parts = []
    for rec, g in tracks.df.groupby("recording", sort=False):
        xy = _source_metres(tracks, rec, g[["lon", "lat"]].to_numpy(float), g["length"].to_numpy(float))
        vid, frame = g["vehicle_id"].to_numpy(), g["frame"].to_numpy()
        native = native_step(np.zeros(len(vid), np.int64), vid, frame)[1:]  # 1 frame at 10 Hz, 2 at 5 Hz
        cont = (vid[1:] == vid[:-1]) & (frame[1:] - frame[:-1] == native)
        step = (xy[1:] - xy[:-1])[cont]
        keep = np.hypot(step[:, 0], step[:, 1]) >= min_step
        idx = np.flatnonzero(cont)[keep] + 1
        parts.append(pd.DataFrame({
            "rec": rec, "vid": vid[idx], "frame": frame[idx], "x": xy[idx, 0], "y": xy[idx, 1],
            "qx": np.round(step[keep, 0] / tol).astype(np.int64),
            "qy": np.round(step[keep, 1] / tol).astype(np.int64)}))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def find_links(tracks: Tracks, min_run: int = 10, min_vehicles: int = 2, tol: float = 1e-6,
               min_step: float = 0.05) -> list[Link]:
    """Links between the recordings of ``tracks`` (see the module docstring)."""
    if len(tracks.recordings) < 2:
        return []
    s = _steps(tracks, tol, min_step)
    if s.empty:
        return []
    # a step a vehicle repeats within its recording (steady motion, coordinates written with few digits)
    # says nothing about the time offset and would make the join quadratic: keep steps seen at most twice
    s = s[s.groupby(["rec", "vid", "qx", "qy"], sort=False)["frame"].transform("size") <= 2]
    # only steps that occur in two or more recordings can link them
    s = s[s.groupby(["vid", "qx", "qy"], sort=False)["rec"].transform("nunique") > 1]
    by_rec = {r: g for r, g in s.groupby("rec", sort=True)}
    links = []
    for a, b in _candidate_pairs(s, min_run, min_vehicles):
        # one join per candidate pair of recordings: memory follows one pair's matches
        ln = _link(by_rec[a].merge(by_rec[b], on=["vid", "qx", "qy"], suffixes=("_a", "_b")), a, b,
                   min_run, min_vehicles, tol)
        if ln is not None:
            links.append(ln)
    _check_agreement(tracks, links, tol_m=max(1e-3, 1000 * tol))
    return links


CANDIDATE_CHUNK = 4_000_000  # pairs of rows coded at a time by _candidate_pairs (32 MB of codes)


def _candidate_pairs(s: pd.DataFrame, min_run: int, min_vehicles: int) -> list[tuple[str, str]]:
    """The pairs of recordings, in name order, that hold ``min_vehicles`` vehicle ids each with ``min_run``
    or more equal steps at one and the same time offset: a link needs that (and a translation they agree
    on, which ``_link`` finds), so no other pair can link. Counted over all recordings at once from each
    step key's rows: the (pair, vehicle, offset) of every two rows of a key in two recordings, which are
    exactly the rows that joining the pair would give. Instead of joining every pair of recordings
    (quadratic: 200 recordings took 82 s) or every pair sharing a few keys (on highD-like recordings, ids
    restarting per file and positions with 2 decimals, most pairs share some by chance; chance equal steps
    scatter over offsets, a copy's line up on one)."""
    if s.empty:  # no step in two recordings
        return []
    names, rec = np.unique(s["rec"].to_numpy().astype(str), return_inverse=True)
    vids, vid = np.unique(s["vid"].to_numpy(), return_inverse=True)
    key = s.groupby(["vid", "qx", "qy"], sort=False).ngroup().to_numpy()
    frame = s["frame"].to_numpy(np.int64)
    order = np.lexsort((frame, rec, key))  # rows sorted by key, then recording (the key holds the vehicle)
    key, rec, vid, frame = key[order], rec[order], vid[order], frame[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    size = np.diff(np.r_[start, len(key)])
    # each (pair, vehicle, offset) as one integer: pair and vehicle codes times the span of offsets
    R, V, span = len(names), len(vids), 2 * int(frame.max() - frame.min()) + 1
    if (R * R * V) * span >= 2 ** 62:
        raise DataError(f"{R} recordings of {V} vehicle ids over {span // 2} frames: too many to look for "
                         "overlaps between them at once")
    low, codes, counts = int(frame.min() - frame.max()), [], []
    for k in np.unique(size[size > 1]):  # the keys of k rows: their k (k - 1) / 2 pairs of rows at once
        i, j = np.triu_indices(k, 1)
        first = start[size == k]
        per = max(1, CANDIDATE_CHUNK // len(i))  # keys per chunk: memory follows the chunk, not all pairs
        for c in range(0, len(first), per):
            rows = first[c:c + per, None] + np.arange(k)
            ri, rj = rows[:, i].ravel(), rows[:, j].ravel()  # rec[ri] <= rec[rj]: sorted by recording
            other = rec[ri] != rec[rj]
            ri, rj = ri[other], rj[other]
            # frame in a = frame in b + offset, a the first by name
            u, n = np.unique(((rec[ri].astype(np.int64) * R + rec[rj]) * V + vid[ri]) * span
                             + (frame[ri] - frame[rj] - low), return_counts=True)
            codes.append(u)
            counts.append(n)
    if not codes:
        return []
    code, inv = np.unique(np.concatenate(codes), return_inverse=True)  # the chunks' counts merged
    n = np.bincount(inv, weights=np.concatenate(counts)).astype(np.int64)
    code = code[n >= min_run]  # (pair, vehicle, offset) with enough equal steps
    pair, off = code // (V * span), code % span
    po, nv = np.unique(pair * span + off, return_counts=True)  # vehicles per (pair, offset)
    pair = np.unique(po[nv >= min_vehicles] // span)
    return [(str(names[c // R]), str(names[c % R])) for c in pair]


def _link(m: pd.DataFrame, a: str, b: str, min_run: int, min_vehicles: int, tol: float) -> Link | None:
    """The best (offset, translation) of one pair's matched steps, if enough vehicles agree on it."""
    if m.empty:
        return None
    m = m.assign(d=m["frame_a"] - m["frame_b"],
                 tx=np.round((m["x_a"] - m["x_b"]) / (100 * tol)).astype(np.int64),
                 ty=np.round((m["y_a"] - m["y_b"]) / (100 * tol)).astype(np.int64))
    per_vehicle = m.groupby(["d", "tx", "ty", "vid"], sort=False).size()
    per_vehicle = per_vehicle[per_vehicle >= min_run].reset_index(name="n")
    if per_vehicle.empty:
        return None
    cand = per_vehicle.groupby(["d", "tx", "ty"], sort=False).agg(vehicles=("vid", "nunique"),
                                                                 steps=("n", "sum")).reset_index()
    cand = cand[cand["vehicles"] >= min_vehicles]
    if cand.empty:
        return None
    best = cand.sort_values(["vehicles", "steps"], ascending=False).iloc[0]
    sel = m[(m["d"] == best["d"]) & (m["tx"] == best["tx"]) & (m["ty"] == best["ty"])]
    t = (float((sel["x_a"] - sel["x_b"]).median()), float((sel["y_a"] - sel["y_b"]).median()))
    return Link(a, b, int(best["d"]), t, int(best["vehicles"]), int(best["steps"]))


def _check_agreement(tracks: Tracks, links: list[Link], tol_m: float) -> None:
    """Linked recordings must agree wherever both hold a vehicle at the same moment."""
    df = tracks.df
    for ln in links:
        pa, pb = df[df["recording"] == ln.a], df[df["recording"] == ln.b]
        both = pa.merge(pb.assign(frame=pb["frame"] + ln.frame_offset), on=["vehicle_id", "frame"],
                        suffixes=("_a", "_b"))
        if both.empty:
            continue
        src = {side: _source_metres(tracks, rec, both[[f"lon_{side}", f"lat_{side}"]].to_numpy(float),
                                    both[f"length_{side}"].to_numpy(float))
               for side, rec in (("a", ln.a), ("b", ln.b))}
        gap = np.hypot(*(src["a"] - src["b"] - np.asarray(ln.translation)).T)
        if (gap > tol_m).any():
            i = int(np.argmax(gap))
            r = both.iloc[i]
            raise DataError(
                f"{ln.a} and {ln.b} hold the same moments (offset {ln.frame_offset} frames, shown by "
                f"{ln.vehicles} vehicles) but disagree on vehicle {int(r['vehicle_id'])} at frame "
                f"{int(r['frame'])} of {ln.a}: positions {gap[i]:.3f} m apart ({int((gap > tol_m).sum())} such "
                f"points); two files claim the same vehicle at the same time with different states")


def group_recordings(recordings: list[str], links: list[Link]) -> dict[str, tuple[int, int]]:
    """{recording: (group index, frame offset onto the group's time axis)}; unlinked recordings are groups
    of one with offset 0, and the earliest-starting offset of a group is 0. Offsets that contradict each
    other around a cycle of links are an error."""
    adj: dict[str, list[tuple[str, int]]] = {r: [] for r in recordings}
    for ln in links:
        adj[ln.a].append((ln.b, -ln.frame_offset))  # frame_b = frame_a - d
        adj[ln.b].append((ln.a, ln.frame_offset))
    out: dict[str, tuple[int, int]] = {}
    group = 0
    for root in recordings:  # sorted, so group numbers and offsets do not depend on the link order
        if root in out:
            continue
        out[root] = (group, 0)
        stack = [root]
        while stack:
            r = stack.pop()
            base = out[r][1]
            for other, delta in adj[r]:
                # group time = frame + offset; frame_other = frame_r + delta -> offset_other = offset_r - delta
                off = base - delta
                if other in out:
                    if out[other][1] != off:
                        raise DataError(f"recordings {r} and {other}: their links give contradicting time "
                                         f"offsets ({out[other][1]} and {off} frames)")
                    continue
                out[other] = (group, off)
                stack.append(other)
        # the smallest offset of a group is 0: a recording alone keeps its own frames (and time blocks)
        members = [r for r, (g, _) in out.items() if g == group]
        low = min(out[r][1] for r in members)
        for r in members:
            out[r] = (group, out[r][1] - low)
        group += 1
    return out
