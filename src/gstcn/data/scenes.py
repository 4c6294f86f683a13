"""Windows and scenes, as the paper builds them, stored compactly.

A scene is (recording, t0, centre vehicle, member vehicles in canonical order):
  * t0 is the last observed frame; history = the ``hist_steps`` points up to and including t0 at 5 Hz,
    future = the ``fut_steps`` points after t0 (defaults: 3 s -> 16 points incl. t0, 5 s -> 25 points).
  * the centre vehicle is observed at every history and future point (so centre RMSE is defined), or, with
    ``centre_future_seconds``, at every history point and its first ``centre_fut_steps`` future ones;
  * members are all vehicles present at t0 within +-``lon_range`` m of the centre longitudinally and in the
    centre's own lane or one of the ``adjacent_lanes`` lanes on each side (where a lane is unknown, within
    ``lateral_range`` m laterally). Members may be only partly observed: masks mark missing points.
  * canonical order (the TDE convolves over neighbouring vehicle indices, so order matters):
    ``order='lane'``: by lane from left to right, and within a lane from front to rear (default);
    ``order='longitudinal'``: front to rear regardless of lane. Ties break by vehicle id.

Storage is ragged and compact: the 5 Hz tracks once (positions, lane, validity) and, per scene, only the
list of member track indices; windows are gathered from the tracks on demand (``gather``).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import ConfigError, DataError
from ..spec import DEFAULT_SPEC, ORDERS, SceneSpec
from .clean import MAX_PLAUSIBLE_SPEED
from .tracks import FRAME_DT, SourceTransform, Tracks, transform_from_dict

SPLITS = ("train", "val", "test")


@dataclass
class SceneConfig:
    """How scenes are cut (``gstcn prepare``); :meth:`spec` is the part a model is bound to."""

    hist_seconds: float = DEFAULT_SPEC.hist_seconds
    fut_seconds: float = DEFAULT_SPEC.fut_seconds
    hz: float = DEFAULT_SPEC.hz
    stride_seconds: float = 1.0  # between consecutive t0 of one recording
    lon_range: float = DEFAULT_SPEC.lon_range
    adjacent_lanes: int = DEFAULT_SPEC.adjacent_lanes
    lateral_range: float = DEFAULT_SPEC.lateral_range  # used only where a lane id is unknown (0)
    order: str = "lane"
    split_speed: float = MAX_PLAUSIBLE_SPEED  # m/s: a faster step cuts a track in two (prepare: --max-speed)
    # seconds of its future a centre must be observed for (prepare: --centre-future); None: the whole future.
    # Shorter makes scenes of sites whose tracks are shorter than a window (MONA-Merge), for training: the
    # loss and the metrics count only observed future points, and such scenes have no centre RMSE at 5 s
    centre_future_seconds: float | None = None

    def __post_init__(self):
        _positive(self, {"hz": "", "stride_seconds": "--stride", "lon_range": "--range", "lateral_range": "",
                         "split_speed": "--max-speed"})
        _positive(self, {"hist_seconds": "--history", "fut_seconds": "--future"}, hi=600.0)
        self.step  # noqa: B018 - raises where hz does not divide the 10 Hz frames
        if self.hist_steps < 2 or self.fut_steps < 1:
            raise ConfigError(f"--history {self.hist_seconds:g} s / --future {self.fut_seconds:g} s at {self.hz:g} Hz "
                              f"give {self.hist_steps} history and {self.fut_steps} future points; at least 2 and 1 "
                              f"are needed")
        if self.centre_future_seconds is not None:
            _positive(self, {"centre_future_seconds": "--centre-future"}, hi=self.fut_seconds)
            points = self.centre_future_seconds * self.hz
            if abs(points - round(points)) > 1e-9:  # a minimum observed time: rounding down would break it
                raise ConfigError(f"--centre-future {self.centre_future_seconds:g} s at {self.hz:g} Hz is not a "
                                  f"whole number of future points ({points:g}); use a multiple of {1 / self.hz:g} s")
        if not isinstance(self.adjacent_lanes, (int, np.integer)) or not 0 <= self.adjacent_lanes <= 20:
            raise ConfigError(f"--adjacent-lanes must be a whole number 0..20, got {self.adjacent_lanes!r}")
        if self.order not in ORDERS:
            raise ConfigError(f"unknown vehicle order {self.order!r}; use one of {', '.join(ORDERS)}")

    @property
    def step(self) -> int:  # raw 10 Hz frames per sample
        s = round(1.0 / (self.hz * FRAME_DT))
        if abs(s * self.hz * FRAME_DT - 1.0) > 1e-9:
            raise ConfigError(f"hz={self.hz} does not divide the 10 Hz source rate")
        return s

    @property
    def hist_steps(self) -> int:
        return int(round(self.hist_seconds * self.hz)) + 1

    @property
    def fut_steps(self) -> int:
        return int(round(self.fut_seconds * self.hz))

    @property
    def centre_fut_steps(self) -> int:  # future points a centre is observed at
        if self.centre_future_seconds is None:
            return self.fut_steps
        return int(round(self.centre_future_seconds * self.hz))

    def spec(self) -> SceneSpec:
        return SceneSpec(hz=self.hz, hist_steps=self.hist_steps, fut_steps=self.fut_steps, lon_range=self.lon_range,
                         adjacent_lanes=self.adjacent_lanes, lateral_range=self.lateral_range, order=self.order)


@dataclass
class SplitConfig:
    method: str = "time"  # 'time' (blocks of time), 'vehicle' (by centre vehicle id) or 'random' (paper)
    fractions: tuple[float, float, float] = (0.7, 0.1, 0.2)
    block_seconds: float = 60.0
    seed: int = 0
    test_sites: tuple[str, ...] = ()  # sites held out whole for testing (cross-site evaluation)
    # cross-validation: the keys (time blocks, vehicles, windows) dealt into ``folds`` folds, ``fold`` the test
    # split, the rest train and val by the first two fractions (0: no folds, --fractions alone)
    folds: int = 0
    fold: int = 0

    def __post_init__(self):
        if self.method not in ("time", "vehicle", "random"):
            raise ConfigError(f"unknown split method {self.method!r}; use 'time', 'vehicle' or 'random'")
        if self.folds == 1 or self.folds < 0 or (self.folds and not 0 <= self.fold < self.folds) \
                or (not self.folds and self.fold):
            raise ConfigError(f"--folds must be 0 (none) or at least 2, and --fold one of 0..folds-1; got --folds "
                              f"{self.folds} --fold {self.fold}")
        if self.folds and self.test_sites:
            raise ConfigError("--folds takes the test split from the folds; --test-sites holds sites out as the test "
                              "split: give one of them")
        _positive(self, {"block_seconds": "--block"})
        f = np.asarray(self.fractions, float)
        if f.shape != (3,) or not np.isfinite(f).all() or (f < 0).any() or f.sum() <= 0:
            raise ConfigError(f"--fractions must be three non-negative numbers (train val test) with a positive "
                              f"sum, got {self.fractions}")


def _positive(cfg, fields: dict, hi: float = 1e9) -> None:
    """Each field a finite number in (0, hi]; the error names the command-line option."""
    for name, option in fields.items():
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not np.isfinite(v) or not 0 < v <= hi:
            raise ConfigError(f"{option + ' (' + name + ')' if option else name} must be a number in (0, {hi:g}], "
                              f"got {v!r}")


@dataclass
class SceneDataset:
    # 5 Hz tracks, one dense run of samples per (recording, vehicle)
    trk_rec: np.ndarray
    trk_vid: np.ndarray
    trk_start: np.ndarray  # first frame (10 Hz frame number)
    trk_len: np.ndarray
    trk_off: np.ndarray
    trk_length: np.ndarray  # vehicle length, m (to map centres back to front bumpers)
    pos: np.ndarray  # float64 [R, 2] lon, lat (m)
    lane: np.ndarray  # int16 [R]
    valid: np.ndarray  # bool [R]
    # scenes
    sc_rec: np.ndarray
    sc_t0: np.ndarray
    sc_centre: np.ndarray  # index of the centre inside the member list
    sc_off: np.ndarray
    sc_n: np.ndarray
    members: np.ndarray
    split: np.ndarray  # int8: 0 train, 1 val, 2 test, -1 left out (straddles a split boundary)
    recordings: list[str]
    transforms: dict[str, SourceTransform]
    config: SceneConfig
    meta: dict = field(default_factory=dict)
    # vehicle split only: each track's split; a member's future is ground truth only in its own split
    # (-1: ground truth in any scene, for the tracks of a dataset without per-track splits joined by concat)
    trk_split: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.sc_t0)

    def check(self, name: str) -> None:
        """Raise a DataError naming ``name`` and the array if the arrays do not describe consistent scenes
        of finite, in-range values (a damaged or hand-edited cache must not reach a model as garbage)."""
        def bad(what):
            raise DataError(f"{name}: inconsistent prepared dataset: {what}")
        T, R, S, M = len(self.trk_vid), len(self.pos), len(self.sc_t0), len(self.members)
        for k in ("trk_rec", "trk_start", "trk_len", "trk_off", "trk_length"):
            if getattr(self, k).shape != (T,):
                bad(f"{k} has shape {getattr(self, k).shape}, trk_vid has {T} tracks")
        if self.pos.shape != (R, 2) or self.lane.shape != (R,) or self.valid.shape != (R,):
            bad(f"pos {self.pos.shape} / lane {self.lane.shape} / valid {self.valid.shape} disagree")
        for k in ("sc_rec", "sc_centre", "sc_off", "sc_n", "split"):
            if getattr(self, k).shape != (S,):
                bad(f"{k} has shape {getattr(self, k).shape}, sc_t0 has {S} scenes")
        if self.valid.dtype != bool:
            bad(f"valid is {self.valid.dtype}, not bool")
        if T and ((self.trk_off < 0).any() or (self.trk_len < 1).any() or (self.trk_off + self.trk_len > R).any()):
            bad("a track's rows (trk_off, trk_len) lie outside pos")
        if T and ((self.trk_rec < 0).any() or (self.trk_rec >= len(self.recordings)).any()):
            bad("trk_rec names a recording that is not in the list")
        if S and ((self.sc_rec < 0).any() or (self.sc_rec >= len(self.recordings)).any()):
            bad("sc_rec names a recording that is not in the list")
        if S and ((self.sc_n < 1).any() or (self.sc_off < 0).any() or (self.sc_off + self.sc_n > M).any()):
            bad("a scene's members (sc_off, sc_n) lie outside members")
        if S and ((self.sc_centre < 0).any() or (self.sc_centre >= self.sc_n).any()):
            bad("sc_centre is not one of its scene's members")
        if M and ((self.members < 0).any() or (self.members >= T).any()):
            bad("members holds a track index that does not exist")
        if S and not np.isin(self.split, (-1, 0, 1, 2)).all():
            bad("split holds values other than -1, 0, 1, 2")
        if self.trk_split is not None and self.trk_split.shape != (T,):
            bad(f"trk_split has shape {self.trk_split.shape}, not ({T},)")
        p = self.pos[self.valid]
        if not np.isfinite(p).all() or (len(p) and np.abs(p).max() > 1e6):
            bad("an observed position is not finite or beyond 1e6 m")
        if not (np.isfinite(self.trk_length).all() and (self.trk_length > 0).all()):
            bad("a vehicle length is not a positive number")

    @property
    def spec(self) -> SceneSpec:
        """The scene contract of these scenes (what a model trained on them reads and writes)."""
        return self.config.spec()

    def recording_sites(self) -> np.ndarray:
        """The site (road section) of every recording, as the reader named it (datasets prepared before
        sites existed: the recording's own name)."""
        sites = self.meta.get("sites", {})
        return np.array([sites.get(r, r) for r in self.recordings], dtype=object)

    def scene_sites(self) -> np.ndarray:
        """The site of every scene: its recording's."""
        per_rec = self.recording_sites()
        return per_rec[self.sc_rec] if len(per_rec) else np.zeros(0, dtype=object)

    def site_indices(self, site: str, split: str | None = None) -> np.ndarray:
        idx = self.indices(split)
        return idx[self.scene_sites()[idx] == site]

    def recording_groups(self) -> tuple[np.ndarray, np.ndarray]:
        """(group index, frame offset onto the group's time axis) per recording index: recordings that
        hold the same vehicle-moments share a group (``data/overlap.py``); datasets prepared before groups
        existed have one group per recording."""
        groups = self.meta.get("groups", {}).get("recording_group", {})
        g = np.array([groups.get(r, (-1, 0))[0] for r in self.recordings], np.int64)
        off = np.array([groups.get(r, (-1, 0))[1] for r in self.recordings], np.int64)
        lone = g < 0
        g[lone] = (g.max() + 1 if (~lone).any() else 0) + np.arange(int(lone.sum()))
        return g, off

    def time_blocks(self, block_seconds: float) -> tuple[np.ndarray, np.ndarray]:
        """(key, crosses) per scene for the 'time' split: key = (recording group, block of ``block_seconds``
        on the group's time axis in which the window's span [t0 - history, t0 + future] starts); crosses: the
        span ends in another block."""
        c = self.config
        group, offset = self.recording_groups()
        block = max(1, int(round(block_seconds / FRAME_DT)))
        start = self.sc_t0 + offset[self.sc_rec] - (c.hist_steps - 1) * c.step  # on the group's time axis
        end = self.sc_t0 + offset[self.sc_rec] + c.fut_steps * c.step
        b0, b1 = start // block, end // block
        return group[self.sc_rec] * (1 << 32) + b0, b0 != b1

    def indices(self, split: str | None) -> np.ndarray:
        """Scene indices of a split; None: every scene in a split; "all": every scene, those left out at
        time-block boundaries (-1) included (to score or predict a file the model never saw as a whole)."""
        if split == "all":
            return np.arange(len(self))
        if split is None:
            return np.flatnonzero(self.split >= 0)
        return np.flatnonzero(self.split == SPLITS.index(split))

    def gather(self, idx) -> dict[str, np.ndarray]:
        """Padded arrays for scenes ``idx`` (absolute road-frame positions, metres).

        hist [B, N, Th, 2], fut [B, N, Tf, 2], hist_mask [B, N, Th], fut_mask [B, N, Tf], veh_mask [B, N],
        centre [B], track [B, N] (-1 padding). Missing points are NaN in hist/fut.
        """
        idx = np.atleast_1d(np.asarray(idx, np.int64))
        cfg = self.config
        th, tf, step = cfg.hist_steps, cfg.fut_steps, cfg.step
        ns = self.sc_n[idx]
        nmax = int(ns.max()) if len(idx) else 0
        b = len(idx)
        track = np.full((b, nmax), -1, np.int64)
        col = np.arange(nmax)
        veh_mask = col[None, :] < ns[:, None]
        rows_b, cols_n = np.nonzero(veh_mask)
        track[rows_b, cols_n] = self.members[self.sc_off[idx][rows_b] + cols_n]
        rel = np.arange(-(th - 1), tf + 1) * step  # frames relative to t0
        frames = self.sc_t0[idx][:, None, None] + rel[None, None, :]  # [B,1,T]
        t = track.clip(min=0)
        k = (frames - self.trk_start[t][:, :, None]) // step  # sample index inside the track
        inside = (k >= 0) & (k < self.trk_len[t][:, :, None]) & veh_mask[:, :, None]
        rows = np.where(inside, self.trk_off[t][:, :, None] + k.clip(min=0), 0)
        ok = inside & self.valid[rows]
        if self.trk_split is not None:  # vehicle split: other splits' vehicles are inputs, not ground truth
            own = (self.trk_split[t] == self.split[idx][:, None]) | (self.trk_split[t] < 0) | ~veh_mask
            ok[:, :, th:] &= own[:, :, None]
        xy = np.where(ok[..., None], self.pos[rows], np.nan)
        return {"hist": xy[:, :, :th], "fut": xy[:, :, th:], "hist_mask": ok[:, :, :th], "fut_mask": ok[:, :, th:],
                "veh_mask": veh_mask, "centre": self.sc_centre[idx].astype(np.int64), "track": track,
                "scene": idx}

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write one uncompressed .npz (fast to load); written to a temp file and renamed (atomic)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"recordings": self.recordings, "transforms": {k: v.to_dict() for k, v in self.transforms.items()},
                "config": asdict(self.config), "spec": self.spec.to_dict(), "meta": self.meta,
                "format": "gstcn-scenes-1"}
        self.check(str(path))
        tmp = path.with_name(path.name + ".tmp.npz")
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        if self.trk_split is not None:
            arrays["trk_split"] = self.trk_split
        np.savez(tmp, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "SceneDataset":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such prepared dataset (run `gstcn prepare` first)")
        try:
            with np.load(path, allow_pickle=False) as npz:
                z = {k: npz[k] for k in npz.files}  # read whole: the file is closed on every path
            meta = json.loads(bytes(z["meta"]).decode())
        except Exception as exc:
            raise DataError(f"{path}: not a gstcn prepared dataset: {exc}") from exc
        if meta.get("format") != "gstcn-scenes-1":
            raise DataError(f"{path}: unknown dataset format {meta.get('format')!r}")
        missing = [k for k in _ARRAYS if k not in z]
        if missing:
            raise DataError(f"{path}: prepared dataset lacks the array(s) {missing}; prepare it again")
        try:
            ds = cls(**{k: z[k] for k in _ARRAYS}, recordings=meta["recordings"],
                     transforms={k: transform_from_dict(v) for k, v in meta["transforms"].items()},
                     config=SceneConfig(**meta["config"]), meta=meta["meta"],
                     trk_split=z.get("trk_split"))
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{path}: prepared dataset's description (meta) is incomplete or damaged: "
                            f"{type(exc).__name__}: {exc}") from None
        try:
            ds.check(str(path))
        except DataError:
            raise
        except (TypeError, ValueError) as exc:  # e.g. text where numbers belong
            raise DataError(f"{path}: inconsistent prepared dataset: {type(exc).__name__}: {exc}") from None
        ds.path = path  # (not a field: where it was read from, for messages; a subset has none)
        return ds

    def member_rows(self, scene_idx) -> np.ndarray:
        """Positions in ``members`` of the vehicles of scenes ``scene_idx``, scene after scene."""
        scene_idx = np.asarray(scene_idx, np.int64)
        n = self.sc_n[scene_idx].astype(np.int64)
        start = np.repeat(self.sc_off[scene_idx].astype(np.int64) - (np.cumsum(n) - n), n)
        return start + np.arange(int(n.sum()))

    def subset(self, scene_idx: np.ndarray) -> "SceneDataset":
        """The same tracks with only some scenes (used by experiments and tests)."""
        scene_idx = np.asarray(scene_idx, np.int64)
        n = self.sc_n[scene_idx]
        off = (np.cumsum(n) - n).astype(np.int64)  # (np.r_[0, ...] would leave one offset for no scene)
        mem = self.members[self.member_rows(scene_idx)]
        kw = {k: getattr(self, k) for k in _ARRAYS}
        kw.update(sc_rec=self.sc_rec[scene_idx], sc_t0=self.sc_t0[scene_idx], sc_centre=self.sc_centre[scene_idx],
                  sc_off=off, sc_n=n, members=mem, split=self.split[scene_idx])
        return SceneDataset(**kw, recordings=self.recordings, transforms=self.transforms, config=self.config,
                            meta=dict(self.meta), trk_split=self.trk_split)


    def same_spec(self, other: "SceneDataset") -> bool:
        """Whether ``other``'s scenes are cut as these are (spec and raw frame step): what ``concat`` needs."""
        return other.spec == self.spec and other.config.step == self.config.step

    def concat(self, other: "SceneDataset", split: str | None = None) -> "SceneDataset":
        """These scenes and ``other``'s in one dataset (the scene configs must agree); with ``split`` every
        scene of ``other`` is put into that split (training on extra data: ``split='train'``)."""
        if not self.same_spec(other):
            raise ValueError(f"cannot join datasets of different scene specs: {self.spec} and {other.spec}")
        clash = set(self.recordings) & set(other.recordings)
        if clash:
            raise ValueError(f"both datasets hold recordings named {sorted(clash)[:3]}; prepare them apart")
        nrec, ntrk, nrow, nmem = len(self.recordings), len(self.trk_vid), len(self.pos), len(self.members)
        shift = {"trk_rec": nrec, "trk_off": nrow, "sc_rec": nrec, "sc_off": nmem, "members": ntrk}
        # (only the index arrays are shifted: adding 0 to the bool ``valid`` would make it int64)
        kw = {k: np.concatenate([getattr(self, k), getattr(other, k) + shift[k] if k in shift else getattr(other, k)])
              for k in _ARRAYS}
        if split is not None:
            kw["split"] = np.concatenate([self.split, np.full(len(other), SPLITS.index(split), self.split.dtype)])
        trk_split = None
        if self.trk_split is not None or other.trk_split is not None:
            def own(ds):  # a dataset without per-track splits: each track in its scenes' split (or the one given)
                if ds is other and split is not None:
                    return np.full(len(ds.trk_vid), SPLITS.index(split), np.int8)
                # -1, not 0: a time-split dataset's val/test futures must stay ground truth in its own scenes
                return ds.trk_split if ds.trk_split is not None else np.full(len(ds.trk_vid), -1, np.int8)
            trk_split = np.concatenate([own(self), own(other)])
        meta = dict(self.meta)
        meta["sites"] = {**{r: s for r, s in zip(self.recordings, self.recording_sites())},
                         **{r: s for r, s in zip(other.recordings, other.recording_sites())}}
        return SceneDataset(**kw, recordings=self.recordings + other.recordings,
                            transforms={**self.transforms, **other.transforms}, config=self.config, meta=meta,
                            trk_split=trk_split)

    def vehicle_ids(self, idx) -> np.ndarray:
        """Every vehicle id that appears in scenes ``idx`` (unique)."""
        return np.unique(self.trk_vid[self.members[self.member_rows(idx)]])

    def scenes_with_vehicles(self, vids) -> np.ndarray:
        """bool per scene: does any of its vehicles have one of the ids ``vids``."""
        scene = np.repeat(np.arange(len(self)), self.sc_n)
        hit = np.isin(self.trk_vid[self.members[self.member_rows(np.arange(len(self)))]], np.asarray(vids))
        return np.bincount(scene[hit], minlength=len(self)) > 0


_ARRAYS = ["trk_rec", "trk_vid", "trk_start", "trk_len", "trk_off", "trk_length", "pos", "lane", "valid",
           "sc_rec", "sc_t0", "sc_centre", "sc_off", "sc_n", "members", "split"]


def _dense_tracks(df: pd.DataFrame, recordings: list[str], step: int, split_gap: int | None = None,
                  split_speed: float | None = None):
    """5 Hz dense runs per (recording, vehicle). df must be sorted by recording, vehicle, frame.

    A vehicle's samples more than ``split_gap`` frames apart start a new run: no scene window spans such a
    gap, so nothing is lost, and the arrays grow with the samples, not with the span of frame numbers (one
    stray frame number of 1e9 would otherwise ask for gigabytes). A step faster than ``split_speed`` m/s
    (a teleport: an id handed to another vehicle, a tracking swap; cleaning removes only isolated spikes)
    also starts a new run, so no window holds it as motion."""
    d = df[df["frame"] % step == 0]
    rec_code = pd.Categorical(d["recording"], categories=recordings).codes.astype(np.int32)
    vid = d["vehicle_id"].to_numpy(np.int64)
    frame = d["frame"].to_numpy(np.int64)
    new = np.r_[True, (vid[1:] != vid[:-1]) | (rec_code[1:] != rec_code[:-1])]
    if split_gap is not None:
        new[1:] |= np.diff(frame) > split_gap
    if split_speed is not None:
        xy = d[["lon", "lat"]].to_numpy(float)
        dist = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        new[1:] |= dist > split_speed * np.maximum(np.diff(frame), 1) * FRAME_DT
    g = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    last = np.r_[first[1:], len(d)] - 1
    start, end = frame[first], frame[last]
    length = ((end - start) // step + 1).astype(np.int64)
    off = np.r_[0, np.cumsum(length)[:-1]].astype(np.int64)
    R = int(length.sum())
    pos = np.full((R, 2), np.nan)
    lane = np.zeros(R, np.int16)
    valid = np.zeros(R, bool)
    rows = off[g] + (frame - start[g]) // step
    pos[rows] = d[["lon", "lat"]].to_numpy(float)
    lane[rows] = d["lane"].to_numpy(np.int16)
    valid[rows] = True
    trk = dict(trk_rec=rec_code[first], trk_vid=vid[first], trk_start=start, trk_len=length, trk_off=off,
               trk_length=d["length"].to_numpy(np.float32)[first])
    return trk, pos, lane, valid, (rec_code, frame, g, rows)


GATHERED_PER_VEHICLE = ("hist", "fut", "hist_mask", "fut_mask", "veh_mask", "track")  # gather's [B, N, ...]


def reorder_vehicles(g: dict, order: np.ndarray) -> dict:
    """Gathered scenes (``SceneDataset.gather``) with each scene's vehicles in the order ``order`` [B, N] (a
    permutation per scene; new arrays, ``g`` unchanged); the centre index follows."""
    rows = np.arange(len(order))[:, None]
    g = {**g, **{k: g[k][rows, order] for k in GATHERED_PER_VEHICLE}}
    g["centre"] = np.argmax(order == g["centre"][:, None], axis=1)
    return g


def keep_vehicles(g: dict, keep: np.ndarray) -> dict:
    """Gathered scenes with only the vehicles ``keep`` [B, N] (which must hold each centre), closed up in
    their order as a scene prepared without the others would be (GSTCN's TDE convolves over neighbouring
    vehicle indices); the removed ones become padding. New arrays, ``g`` unchanged."""
    keep = keep & g["veh_mask"]
    if not keep[np.arange(len(keep)), g["centre"]].all():
        raise ValueError("keep_vehicles: every scene's centre vehicle must be kept")
    g = reorder_vehicles(g, np.argsort(~keep, axis=1, kind="stable"))  # kept first, each group in its order
    gone = np.arange(keep.shape[1])[None, :] >= keep.sum(1)[:, None]
    g["veh_mask"] = g["veh_mask"] & ~gone
    for k in ("hist_mask", "fut_mask"):
        g[k] = g[k] & ~gone[..., None]
    for k in ("hist", "fut"):
        g[k] = np.where(gone[..., None, None], np.nan, g[k])
    g["track"] = np.where(gone, -1, g["track"])
    return g


def canonical_order(lane: np.ndarray, lon: np.ndarray, lat: np.ndarray, vid: np.ndarray, order: str) -> np.ndarray:
    """Permutation putting vehicles in the canonical order (see module docstring)."""
    if order == "lane":
        lane_key = np.where(lane > 0, lane, np.floor(lat / 3.66) + 1)
        return np.lexsort((vid, -lon, lane_key))
    if order == "longitudinal":
        return np.lexsort((vid, lat, -lon))
    raise ValueError(f"unknown vehicle order {order!r}; use one of {', '.join(ORDERS)}")


def build_scenes(tracks: Tracks, cfg: SceneConfig | None = None) -> SceneDataset:
    """Cut the tracks into scenes (module docstring): one scene per (recording, t0, centre vehicle).

    Steps: resample every track to the scene rate (``_dense_tracks``: one dense run of samples per
    recording and vehicle); then for each t0 on the stride grid of a recording take the vehicles present at
    t0, put them in canonical order, pick as centres those observed at every point of the window, and give
    each centre the members within its longitudinal range and lanes. Only member track indices are stored;
    ``SceneDataset.gather`` reads the windows from the tracks on demand."""
    cfg = cfg or SceneConfig()
    step, th, tf = cfg.step, cfg.hist_steps, cfg.centre_fut_steps  # tf: the future a centre must have
    recordings = tracks.recordings
    # a run ends where a vehicle is missing for longer than a whole scene window
    window = (cfg.hist_steps + cfg.fut_steps) * step
    on_grid = tracks.df["frame"].to_numpy() % step == 0
    if not on_grid.any():
        raise DataError(f"{tracks.source}: no samples at {cfg.hz:g} Hz (no frame number is a multiple of {step})")
    if not on_grid.all():  # a vehicle of more rows than the grid's step, none on it, would vanish unsaid
        per = tracks.df.assign(_on=on_grid).groupby(["recording", "vehicle_id"])["_on"].agg(["any", "size"])
        # (a 10 Hz vehicle of more than ``step`` rows always has one on the grid; fewer may miss it)
        lost = ~per["any"].to_numpy() & (per["size"].to_numpy() > step)
        if lost.any():
            rec, v = per.index[lost][0]
            raise DataError(f"{tracks.source}: {int(lost.sum())} of {len(per)} vehicles have no sample on the "
                            f"{cfg.hz:g} Hz grid of the scenes (frames a multiple of {step}), e.g. recording {rec} "
                            f"vehicle {v}: a file sampled on other frames per vehicle (every second row kept per "
                            "vehicle?); resample it onto one grid or give the 10 Hz file")
    trk, pos, lane, valid, (rec_code, frame, track_of_row, row_of_sample) = _dense_tracks(
        tracks.df, recordings, step, split_gap=window, split_speed=cfg.split_speed)
    # a track is observed throughout [t0 - (th-1) step, t0 + tf step] <=> its valid count there is th + tf
    valid_before = np.r_[0, np.cumsum(valid)]  # valid samples before each row
    stride = max(1, int(round(cfg.stride_seconds / FRAME_DT)))
    stride = int(np.ceil(stride / step) * step)  # a multiple of the sample step, so t0 is always a sample
    # samples grouped by (recording, frame): who is present at each candidate t0
    order = np.lexsort((frame, rec_code))
    rec_s, frame_s, track_s, row_s = rec_code[order], frame[order], track_of_row[order], row_of_sample[order]
    key = rec_s.astype(np.int64) * (1 << 40) + frame_s  # (recording, frame) in one sortable integer
    sc_rec, sc_t0, sc_centre, sc_n, members = [], [], [], [], []
    on_grid = frame_s % stride == 0
    keys, first_idx, counts = np.unique(key[on_grid], return_index=True, return_counts=True)
    grid_rows = np.flatnonzero(on_grid)
    for k, fi, cnt in zip(keys, first_idx, counts):
        present = grid_rows[fi:fi + cnt]
        t0 = int(k % (1 << 40))
        r = int(k >> 40)
        tr, rw = track_s[present], row_s[present]
        lon, lat, ln = pos[rw, 0], pos[rw, 1], lane[rw]
        perm = canonical_order(ln, lon, lat, trk["trk_vid"][tr], cfg.order)
        tr, rw, lon, lat, ln = tr[perm], rw[perm], lon[perm], lat[perm], ln[perm]
        # centre candidates: observed at every point of the window (of its first tf future points)
        lo = rw - (th - 1)
        hi = rw + tf
        inside = (t0 - (th - 1) * step >= trk["trk_start"][tr]) & \
                 (t0 + tf * step <= trk["trk_start"][tr] + (trk["trk_len"][tr] - 1) * step)
        full = np.zeros(len(tr), bool)
        full[inside] = (valid_before[hi[inside] + 1] - valid_before[lo[inside]]) == th + tf
        cidx = np.flatnonzero(full)
        if len(cidx) == 0:
            continue
        near = np.abs(lon[None, :] - lon[cidx, None]) <= cfg.lon_range
        known = (ln[None, :] > 0) & (ln[cidx, None] > 0)
        lane_ok = np.where(known, np.abs(ln[None, :].astype(int) - ln[cidx, None]) <= cfg.adjacent_lanes,
                           np.abs(lat[None, :] - lat[cidx, None]) <= cfg.lateral_range)
        m = near & lane_ok  # [centres, present vehicles]
        ci, mj = np.nonzero(m)  # row-major: members per centre already in canonical order
        n_per = m.sum(1)
        pos_in = np.cumsum(m, axis=1)[np.arange(len(cidx)), cidx] - 1  # the centre's index among its members
        sc_rec.append(np.full(len(cidx), r, np.int32))
        sc_t0.append(np.full(len(cidx), t0, np.int64))
        sc_centre.append(pos_in.astype(np.int32))
        sc_n.append(n_per.astype(np.int32))
        members.append(tr[mj].astype(np.int32))
    if not sc_t0:
        fut = cfg.fut_seconds if cfg.centre_future_seconds is None else cfg.centre_future_seconds
        raise DataError(f"{tracks.source}: no vehicle is observed for a whole window of "
                         f"{cfg.hist_seconds} s + {fut} s; nothing to predict")
    sc_n_a = np.concatenate(sc_n)
    ds = SceneDataset(**trk, pos=pos, lane=lane, valid=valid, sc_rec=np.concatenate(sc_rec),
                      sc_t0=np.concatenate(sc_t0), sc_centre=np.concatenate(sc_centre),
                      sc_off=np.r_[0, np.cumsum(sc_n_a)[:-1]].astype(np.int64), sc_n=sc_n_a,
                      members=np.concatenate(members), split=np.zeros(len(sc_n_a), np.int8),
                      recordings=recordings, transforms=tracks.transforms, config=cfg,
                      meta={"source": tracks.source, "report": tracks.report})
    return ds


def assign_splits(ds: SceneDataset, cfg: SplitConfig | None = None) -> SceneDataset:
    """Split scenes into train/val/test (in place; returns ds).

    Recordings that hold the same vehicle-moments (``recording_groups``) are one group with one time axis,
    so what is said of a recording below holds for a group of them.
    time: each group is cut into blocks of ``block_seconds`` of its time axis; blocks are shuffled (seeded)
          and given to the splits by ``fractions``; a window whose span [t0 - history, t0 + future] crosses
          a block boundary is left out (split -1), so no two windows of different splits share a moment
          (kept where only one split has a non-zero fraction: all its blocks are one split).
    vehicle: by (group, vehicle id), as CS-LSTM splits by vehicle; a scene takes its centre's split, and a
          member of another split stays an input but its future is not ground truth there (``trk_split``),
          so no (vehicle, time) of the ground truth is in two splits.
    random: every window independently (the paper's split): overlapping windows leak between splits.
    test_sites: every scene of these sites is test; the others are split as above into train and val only
          (their test fraction is left out), so a model is tested on a site it never saw.
    """
    cfg = cfg or SplitConfig()
    fr = np.asarray(cfg.fractions, float)
    if fr.shape != (3,) or (fr < 0).any() or fr.sum() <= 0:
        raise ValueError(f"split fractions must be three non-negative numbers, got {cfg.fractions}")
    held = np.isin(ds.scene_sites(), list(cfg.test_sites)) if cfg.test_sites else np.zeros(len(ds), bool)
    if cfg.test_sites:
        unknown = set(cfg.test_sites) - set(ds.scene_sites().tolist())
        if unknown:
            raise ValueError(f"test sites {sorted(unknown)} are not in the data; its sites are "
                             f"{sorted(set(ds.scene_sites().tolist()))}")
        if held.all():
            raise ValueError(f"every scene is at the test sites {list(cfg.test_sites)}; nothing is left to train on")
        fr = np.array([fr[0], fr[1], 0.0])
    fr = fr / fr.sum()
    rng = np.random.default_rng(cfg.seed)

    def to_split(keys: np.ndarray) -> np.ndarray:
        uk, inv = np.unique(keys, return_inverse=True)
        perm = rng.permutation(len(uk))
        if cfg.folds:
            return folded(perm)[inv]
        counts = np.diff(np.r_[0, np.round(np.cumsum(fr) * len(uk)).astype(int)])
        # with few keys (a handful of recording groups) rounding can leave a split empty: every split with a
        # non-zero fraction gets at least one key, taken from the largest (no change when keys are many)
        for k in np.flatnonzero((fr > 0) & (counts == 0)):
            if counts.max() > 1:
                counts[np.argmax(counts)] -= 1
                counts[k] += 1
        bounds = np.cumsum(counts)
        lab = np.searchsorted(bounds, np.arange(len(uk)), side="right").clip(max=2)
        out = np.empty(len(uk), np.int8)
        out[perm] = lab
        return out[inv]

    def folded(perm: np.ndarray) -> np.ndarray:
        """Keys dealt in the shuffled order ``perm`` into the folds (every seed's folds partition the keys):
        fold ``cfg.fold`` test, of the others the first share (the val fraction of train + val) val."""
        if len(perm) < cfg.folds:
            raise ConfigError(f"--folds {cfg.folds}: the data hold only {len(perm)} keys to deal ({cfg.method} split: "
                              "time blocks, vehicles or windows); give fewer folds (or a shorter --block)")
        out = np.zeros(len(perm), np.int8)
        fold_of = np.empty(len(perm), int)
        fold_of[perm] = np.arange(len(perm)) % cfg.folds
        out[fold_of == cfg.fold] = 2
        rest = perm[fold_of[perm] != cfg.fold]  # the other folds' keys, still in the shuffled order
        n_val = int(round(fr[1] / max(fr[0] + fr[1], 1e-12) * len(rest)))
        if fr[1] > 0 and len(rest) > 1:
            n_val = min(max(n_val, 1), len(rest) - 1)
        if n_val >= len(rest):
            raise ConfigError(f"--folds {cfg.folds} --fold {cfg.fold}: {len(rest)} key(s) outside the test fold, none "
                              "left to train on; give fewer folds or --fractions with no val share")
        out[rest[:n_val]] = 1
        return out

    group, _ = ds.recording_groups()
    held_trk = np.isin(ds.recording_sites()[ds.trk_rec], list(cfg.test_sites))
    ds.trk_split = None
    split = np.full(len(ds), 2, np.int8)  # held-out sites stay test
    if cfg.method == "time":
        key, crosses = ds.time_blocks(cfg.block_seconds)
        split[~held] = to_split(key[~held])
        if (fr > 0).sum() > 1 or cfg.folds:  # with one split (--fractions 1 0 0) no boundary is between two
            split[crosses & ~held] = -1
    elif cfg.method == "vehicle":
        trk_split = np.full(len(ds.trk_rec), 2, np.int8)
        trk_split[~held_trk] = to_split((group[ds.trk_rec] * (1 << 40) + ds.trk_vid)[~held_trk])
        ds.trk_split = trk_split
        split = trk_split[ds.members[ds.sc_off + ds.sc_centre]].copy()
    elif cfg.method == "random":
        split[~held] = to_split(np.arange(len(ds))[~held])
    else:
        raise ValueError(f"unknown split method {cfg.method!r}; use 'time', 'vehicle' or 'random'")
    ds.split = split
    ds.meta["split"] = asdict(cfg)
    return ds
