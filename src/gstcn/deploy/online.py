"""Online prediction for a live stack: one frame of tracked vehicles in, predictions for all of them out.

    predictor = OnlinePredictor(load_model("best.ckpt"))
    for t, ids, xy in frames:                       # e.g. 10 Hz from the tracker
        out = predictor.update(t, ids, xy)          # lanes=..., ego=... optional
        out.ids, out.mean [n, F, 2], out.cov [n, F, 2, 2], out.latency_ms

How the rolling history is kept:
  * per vehicle, the observations of the last ``history`` seconds (+ ``max_gap``) are stored with their
    times; any input rate works (5 Hz, 10 Hz, irregular);
  * at each call the model's history (its scene spec: ``hist_steps`` points at ``hz``, by default 16 at
    5 Hz) ending at the call's time is read off by linear
    interpolation between stored observations. A grid point before a vehicle's first observation, or in
    a gap longer than ``max_gap`` seconds, is missing (masked; the model's input is filled the same way
    as in the batch path), so vehicles entering the scene, skipping frames or coming back are handled;
  * a vehicle absent from the current frame is not predicted; its history is forgotten once it has been
    absent for more than ``max_gap`` seconds.
With ``adapt`` (an ``evaluation.adaptive.SpreadAdapter``) the predictor also scores its own earlier
predictions as the frames that resolve them arrive (each vehicle's position at t_pred + s * dt read off
between its observation before and at that frame, road frame) and recalibrates its spread from them:
once every step's window holds enough errors, each step's covariance is scaled and its dof set to the
t that holds 68% / 95% of them in its 68% / 95% ellipses (README, Evaluation, "Calibration that follows
the road"). The means are the model's; ``OnlinePrediction.dof`` is then the fitted t's.
Vehicles are put in the canonical order the model was trained in (its spec's ``order``, ``data/scenes.py``:
by lane, front to rear within a lane, for every model trained on data prepared by default; a vehicle whose
lane is not given, 0, is placed by its lateral position in 3.66 m lanes from lat 0, as data preparation
places it). Each vehicle is predicted as the centre of its own scene, as the model was trained and evaluated:
the vehicles within +-``lon_range`` m of it (the spec's) in its lane or the ``adjacent_lanes`` on each side
(within ``lateral_range`` m where a lane is unknown), all of the frame's scenes in one batched pass
(``neighbourhood="scene"``, the default). ``neighbourhood="frame"`` predicts the whole frame as one graph
instead, a cheaper pass that the model never saw in training (the default until 2026-12-25: on the US-101
test split's moments its 5 s errors were 4.6% larger). (Until 2026-12-24 a frame without lanes
was ordered front to rear across lanes, which a model trained in lane order reads about 13% worse:
docs/results/vehicle-order/.) Coordinates are
the caller's: with ``transform`` (a ``SourceTransform``) positions are mapped onto the road frame the
model was trained in and the predictions back; without one they are taken to be road-frame metres
(x along the direction of travel, y to the right).
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from itertools import chain

import numpy as np
import torch

from ..data.frame import from_model_frame, to_model_frame
from ..data.scenes import SceneConfig, canonical_order
from ..data.tracks import SourceTransform
from ..errors import ConfigError, DataError
from ..gaussian import fixed_dof, is_axes, mahalanobis2
from ..models.common import apply_tilt
from ..predict import MAX_COORD
from ..spec import SceneSpec, spec_of

MAX_T = 1e11  # s: beyond it float64 seconds cannot tell the 0.2 s steps apart to the millisecond
LATENCY_WINDOW = 10_000  # calls whose latency is kept (``OnlinePredictor.latencies``)
MAX_LANE = 100  # a lane number beyond it is a corrupt field (NGSIM's widest freeway has 8)
NEIGHBOURHOODS = ("scene", "frame")  # what each vehicle is predicted with (module docstring)


def time_tolerance(t: float) -> float:
    """Seconds within which two frame times are the same moment. A caller's clock adds its frame period up
    (t += 0.1) or converts epoch nanoseconds: within the 3 s history, such times drift from the exact grid by
    some units of float64's spacing at t (2.4e-7 s at today's epoch seconds, 1.5e-5 s at MAX_T), and a fixed
    1e-6 s would read a vehicle first seen at the oldest grid point as seen just after it (its first point
    unobserved). 64 spacings cover 60 such steps; at MAX_T that is 1 ms (3 cm at 30 m/s)."""
    return 1e-6 + 64 * float(np.spacing(abs(t)))


def _stages_of(model) -> bool:
    """Whether ``model`` is an eager GSTCN whose per-vehicle stage can run on some vehicles alone (what it
    predicts for a vehicle then equals its forward pass's): not a per-vehicle-dof t, whose forward differs."""
    dof = getattr(model, "student_dof", None)
    return all(hasattr(model, a) for a in ("scene_stage", "vehicle_stage", "tail")) and not (
        dof is not None and getattr(dof, "per_vehicle", False))


def _staged(model) -> bool:
    """Whether ``model`` is a deployed predictor whose per-vehicle stage runs apart from its scene stage
    and says it pays to (``staged``: ``OnnxPredictor`` with workers, ``onnx-parallel``; the fused paths run
    their whole pass: on a replay of USA_US101-24 the split was no faster there, README, Online prediction)."""
    return bool(getattr(model, "staged", False))


@dataclass
class OnlinePrediction:
    t: float
    ids: np.ndarray  # [n] in canonical order
    mean: np.ndarray  # [n, F, 2] caller's coordinates
    cov: np.ndarray  # [n, F, 2, 2]
    observed: np.ndarray  # [n, T] which history points were observed (not missing)
    latency_ms: float  # the whole call: history, batching, model, conversion
    model_ms: float  # the forward pass alone
    # [F] a Student-t model's degrees of freedom per step (mean, cov: the t's); [F, 2] with independent axes
    # (along, across the model frame: --distribution student-t-axes)
    dof: np.ndarray | None = None

    def by_id(self, vid) -> tuple[np.ndarray, np.ndarray]:
        k = np.flatnonzero(self.ids == vid)
        if len(k) == 0:
            raise KeyError(f"vehicle {vid} is not in the frame at t={self.t}")
        return self.mean[k[0]], self.cov[k[0]]


@dataclass
class _Made:
    """A prediction waiting for the frames that show where its vehicles went (``adapt``)."""
    t: float
    ids: np.ndarray  # [n]
    params: torch.Tensor  # [n, F, 5] the model's own, means in road-frame metres
    scored: np.ndarray  # [n, F] bool: this vehicle's error at this step handed to the adapter
    open_from: int = 0  # steps before it are past scoring (all scored, or more than max_gap ago)
    seen_due: int = 0  # steps due by the last frame it was looked at


@dataclass
class _Track:
    born: float  # time of its first observation (a vehicle back after more than max_gap is a new track)
    times: deque = field(default_factory=deque)
    xs: deque = field(default_factory=deque)  # road frame, metres
    ys: deque = field(default_factory=deque)
    lane: int = 0
    length: float = 0.0


class OnlinePredictor:
    def __init__(self, model, spec: SceneSpec | None = None, max_gap: float = 1.0,
                 transform: SourceTransform | None = None, order: str | None = None, adapt=None,
                 neighbourhood: str = "scene", adjacent_lanes: int | None = None,
                 lateral_range: float | None = None, max_speed: float = SceneConfig.split_speed):
        """``spec``: the scene contract to read histories by; by default the model's own (``spec_of``:
        what its checkpoint or exported file says). ``order``: the canonical vehicle order, by default the
        spec's (the one the model was trained in). ``adapt``: a ``SpreadAdapter`` for the spec's future
        steps, to recalibrate the spread from the predictor's own errors (module docstring).
        ``neighbourhood``: "scene" (each vehicle the centre of its own scene: the spec's ``lon_range``,
        ``adjacent_lanes`` lanes each side, ``lateral_range`` m where a lane is unknown, by default the
        spec's: what the model's data was prepared with) or "frame" (the whole frame one graph).
        ``max_speed`` (m/s, prepare's ``--max-speed``): a vehicle that moved faster since its last
        observation starts a new track (an id reused for another vehicle, or a tracker's jump), as data
        preparation cuts its tracks."""
        if neighbourhood not in NEIGHBOURHOODS:
            raise ConfigError(f"neighbourhood: {neighbourhood!r}; use one of {', '.join(NEIGHBOURHOODS)}")
        self.model = model.eval() if hasattr(model, "eval") else model
        self.spec = spec or spec_of(model)
        adjacent_lanes = self.spec.adjacent_lanes if adjacent_lanes is None else adjacent_lanes
        lateral_range = self.spec.lateral_range if lateral_range is None else lateral_range
        if not (adjacent_lanes >= 0 and lateral_range > 0):
            raise ConfigError(f"adjacent_lanes must be >= 0 and lateral_range > 0, got {adjacent_lanes}, "
                              f"{lateral_range}")
        self.neighbourhood, self.adjacent_lanes, self.lateral_range = neighbourhood, adjacent_lanes, lateral_range
        self.max_speed = max_speed
        self.hist_steps, self.dt, self.max_gap = self.spec.hist_steps, self.spec.dt, max_gap
        self.transform = transform
        self.order = order
        self.tracks: dict = {}
        self.latencies: deque = deque(maxlen=LATENCY_WINDOW)  # the most recent calls only: bounded memory
        self._last_t: float | None = None
        dof = fixed_dof(self.model)
        self.dof = None if dof is None else dof.numpy()
        if adapt is not None:
            if dof is not None and is_axes(dof):
                raise ConfigError("adapt: the spread adapter recalibrates bivariate Gaussians and t's; this model "
                                  "predicts independent-axes t's (--distribution student-t-axes)")
            if len(adapt.count) != self.spec.fut_steps:
                raise ConfigError(f"adapt: the adapter keeps {len(adapt.count)} future steps, the model predicts "
                                  f"{self.spec.fut_steps}")
        self.adapt = adapt
        self._made: deque = deque()  # predictions not yet scored in full (adapt)

    @property
    def horizon(self) -> float:
        return (self.hist_steps - 1) * self.dt

    def reset(self) -> None:
        """Forget the tracks and the predictions not yet scored; an adapter keeps its windows (the same
        road and tracker: give a new one for another)."""
        self.tracks.clear()
        self._made.clear()
        self._last_t = None

    def update(self, t: float, ids, positions, lanes=None, lengths=None, ego=None) -> OnlinePrediction:
        """One frame at time ``t`` (s): vehicle ids [n], positions [n, 2] (caller's coordinates), optional
        lanes [n] (1 = leftmost; 0 unknown), lengths [n] (m, for front-bumper sources) and the ego id whose
        position is the origin of the model's frame (default: the first vehicle; predictions do not depend
        on it beyond float rounding)."""
        start = time.perf_counter()
        t, ids, pos, lens, lane_arr = self._checked(t, ids, positions, lanes, lengths, ego)
        n = len(ids)
        road = self.transform.source_to_road(pos, lens) if self.transform is not None else pos
        if not np.isfinite(road).all():
            raise DataError(f"frame at t={t}: a position maps outside the road frame (non-finite)")
        # every input has passed its checks: only now does the predictor's state change
        prev_call, self._last_t = self._last_t, t
        for k, vid in enumerate(ids.tolist()):
            tr = self.tracks.get(vid)
            if tr is not None and math.hypot(road[k, 0] - tr.xs[-1], road[k, 1] - tr.ys[-1]) > \
                    self.max_speed * (t - tr.times[-1]):
                tr = None  # an id handed to another vehicle (or a track jump): a new track, as prepare cuts one
            if tr is None:
                tr = self.tracks[vid] = _Track(t)
            tr.times.append(t)
            tr.xs.append(float(road[k, 0]))
            tr.ys.append(float(road[k, 1]))
            tr.lane, tr.length = int(lane_arr[k]), float(lens[k])
        if self.adapt is not None:
            self._score(t, ids, road, prev_call)
        self._forget(t)
        if n == 0:
            F = self.spec.fut_steps
            fit = self.adapt.fit() if self.adapt is not None else None
            return OnlinePrediction(t, ids, np.zeros((0, F, 2)), np.zeros((0, F, 2, 2)),
                                    np.zeros((0, self.hist_steps), bool), 0.0, 0.0,
                                    (None if self.dof is None else self.dof.copy()) if fit is None else fit[1])
        hist, mask = self._history(t, ids)
        # the order the model was trained in (its spec); without lanes the lane order takes them from lat
        order = self.order or self.spec.order
        vid_key = np.arange(n) if ids.dtype.kind not in "iu" else ids
        perm = canonical_order(lane_arr, road[:, 0], road[:, 1], vid_key, order)
        hist, mask, ids_o, lens_o = hist[perm], mask[perm], ids[perm], lens[perm]
        if self.neighbourhood == "frame":  # one scene of every vehicle, its origin the ego's
            members = np.arange(n)[None]
            centre = np.array([0 if ego is None else int(np.flatnonzero(ids_o == ego)[0])])
            veh = np.ones((1, n), bool)
        else:  # a scene per vehicle, its members in canonical order (padded), it their centre
            members, centre, veh = self._scenes(road[perm], lane_arr[perm])
        # the histories are road-frame metres already (converted as they were stored)
        hm = mask[members] & veh[..., None]
        rel, origin = to_model_frame(hist[members], hm, centre)
        x = (torch.tensor(rel, dtype=torch.float32), torch.from_numpy(hm), torch.from_numpy(veh))
        t_model = time.perf_counter()
        with torch.no_grad():
            if self.neighbourhood == "frame":
                p, origin = self.model(*x)[0].double(), np.broadcast_to(origin[0], (n, 2))
            elif _stages_of(self.model):  # the per-vehicle stage of each scene's centre only (its GRUs)
                rows = torch.from_numpy(np.arange(n) * members.shape[1] + centre)
                # and where the model can, only the vehicles the centre's TDE features reach (centre_stage)
                feats = (self.model.centre_stage(*x, torch.from_numpy(centre)) if hasattr(self.model, "centre_stage")
                         else self.model.scene_stage(*x)[rows])
                p = self.model.vehicle_stage(feats, self.model.tail(*x)[rows])
                p = apply_tilt(self.model, p, *self._centres(x, rows)).double()
            elif _staged(self.model):  # a deployed path cut into its stages (onnx-parallel): the same
                rows = np.arange(n) * members.shape[1] + centre
                feats, tail = self.model.run_scene(*x)
                take = lambda a: a[torch.from_numpy(rows)] if torch.is_tensor(a) else a[rows]
                p = torch.as_tensor(self.model.run_vehicles(take(feats), take(tail)))
                p = apply_tilt(self.model, p, *self._centres(x, torch.from_numpy(rows))).double()
            else:
                p = self.model(*x).double()[np.arange(n), centre]  # [n, F, 5]: each vehicle as its scene's centre
        model_ms = (time.perf_counter() - t_model) * 1e3
        dof = None if self.dof is None else self.dof.copy()  # the caller's to change
        if self.adapt is not None:
            own = p.clone()
            own[..., :2] += torch.from_numpy(np.ascontiguousarray(origin))[:, None]
            self._made.append(_Made(t, ids_o, own, np.zeros((len(ids_o), self.spec.fut_steps), bool)))
            p, d = self.adapt.apply(p, None if dof is None else torch.from_numpy(dof))
            dof = None if d is None else d.numpy()
        mu, cov = from_model_frame(p.numpy(), origin, self.transform, lens_o)
        latency = (time.perf_counter() - start) * 1e3
        self.latencies.append(latency)
        return OnlinePrediction(t, ids_o, mu, cov, mask, latency, model_ms, dof)

    @staticmethod
    def _centres(x, rows):
        """The histories [n, T, 2] and masks [n, T] of the scenes' rows ``rows`` (each scene's centre), for
        the jitter tilt of a prediction assembled from the stages (``models.common.apply_tilt``)."""
        hist, hm = x[0], x[1]
        return hist.reshape(-1, *hist.shape[2:])[rows], hm.reshape(-1, hm.shape[-1])[rows]

    def _scenes(self, road: np.ndarray, lane: np.ndarray):
        """Every vehicle's scene, as ``gstcn prepare`` cuts them (``data/scenes.build_scenes``): for vehicles
        in canonical order with road positions [n, 2] and lanes [n] (0 unknown), members [n, M] (indices,
        padded), each scene's centre index among its members [n] and the members' mask [n, M]."""
        lon, lat = road[:, 0], road[:, 1]
        near = np.abs(lon[None, :] - lon[:, None]) <= self.spec.lon_range
        known = (lane[None, :] > 0) & (lane[:, None] > 0)
        lane_ok = np.where(known, np.abs(lane[None, :] - lane[:, None]) <= self.adjacent_lanes,
                           np.abs(lat[None, :] - lat[:, None]) <= self.lateral_range)
        m = near & lane_ok  # [centres, vehicles]; the diagonal holds
        count = m.sum(1)
        veh = np.arange(count.max())[None, :] < count[:, None]
        members = np.zeros(veh.shape, np.int64)
        members[veh] = np.nonzero(m)[1]  # row-major: each row's members in canonical order
        centre = np.cumsum(m, axis=1)[np.arange(len(m)), np.arange(len(m))] - 1
        return members, centre, veh

    def _score(self, t: float, ids, road, prev_call: float | None) -> None:
        """Hand the adapter the errors of the earlier predictions whose target times this frame has reached:
        step s of a prediction made at t_p is due at tau = t_p + (s + 1) dt; a vehicle of this frame whose
        error there is not yet scored is placed at tau between its observation before tau and this one (no
        farther apart than ``max_gap``), so a step that falls in a short detection dropout is scored at the
        frame the vehicle is back. An id back after more than ``max_gap`` (or reused) is another track:
        the old track's predictions are not scored against it."""
        tol = time_tolerance(t)
        F = self.spec.fut_steps
        sort = np.argsort(ids, kind="stable")
        ids_sorted = ids[sort]
        prev_t = np.full(len(ids), np.nan)
        prev_xy = np.full((len(ids), 2), np.nan)
        born = np.empty(len(ids))
        for k, vid in enumerate(ids.tolist()):
            tr = self.tracks[vid]
            born[k] = tr.born
            if len(tr.times) > 1:
                prev_t[k], prev_xy[k] = tr.times[-2], (tr.xs[-2], tr.ys[-2])
        # a vehicle missing from the last frame and back in this one may fill steps due while it was away;
        # otherwise only the steps that came due since the last frame have anything to score
        returning = prev_call is not None and bool((prev_t < prev_call - tol).any())
        steps, params, truths = [], [], []
        for made in self._made:
            # the open steps whose time tau has come by this frame, and the vehicles with one of them unscored
            due = min(F, int(math.floor((t + tol - made.t) / self.dt)))
            comparable = made.ids.dtype.kind == ids.dtype.kind or {made.ids.dtype.kind, ids.dtype.kind} <= set("iuf")
            fresh, made.seen_due = due > made.seen_due, due
            if due > made.open_from and (fresh or returning) and len(ids) and comparable:
                need = ~made.scored[:, made.open_from:due]  # [n, S]
                rows = np.flatnonzero(need.any(1))
                pos = np.searchsorted(ids_sorted, made.ids[rows]).clip(max=len(ids) - 1)
                # the same vehicle: its id in this frame, on a track that existed when the prediction was made
                here = (ids_sorted[pos] == made.ids[rows]) & (born[sort[pos]] <= made.t + tol)
                rows, k = rows[here], sort[pos][here]
                if len(rows):
                    s_due = np.arange(made.open_from, due)
                    tau = made.t + (s_due + 1) * self.dt  # [S]
                    now = np.abs(t - tau) <= tol
                    between = (prev_t[k][None] <= tau[:, None] + tol) & (t - prev_t[k][None] <= self.max_gap + tol)
                    ok = (now[:, None] | between) & need[rows].T  # [S, vehicles]
                    w = np.where(now[:, None], 1.0,
                                 (tau[:, None] - prev_t[k][None]) / np.maximum(t - prev_t[k], tol)[None])
                    truth = np.where(now[:, None, None], road[k][None],
                                     prev_xy[k][None] + w[..., None] * (road[k] - prev_xy[k])[None])  # [S, V, 2]
                    si, vi = np.nonzero(ok)
                    made.scored[rows[vi], s_due[si]] = True
                    steps.append(s_due[si])
                    params.append(made.params[rows[vi], s_due[si]])
                    truths.append(truth[si, vi])
            # a step more than max_gap ago can no longer be placed (a later frame is farther than that from any
            # observation before it): steps j = s + 1 with t_p + j dt < t - max_gap are closed
            past = math.ceil((t - self.max_gap - tol - made.t) / self.dt) - 1
            made.open_from = max(made.open_from, min(max(past, 0), F))
        if steps:
            steps = np.concatenate(steps)
            d2 = mahalanobis2(torch.cat(params), torch.from_numpy(np.concatenate(truths))).numpy()
            for s in np.unique(steps):
                self.adapt.add(int(s), d2[steps == s])
        while self._made and self._made[0].open_from >= F:
            self._made.popleft()

    def _checked(self, t, ids, positions, lanes, lengths, ego):
        """Validate one frame without touching any state; returns (t, ids, positions, lengths, lanes)."""
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise TypeError(f"t must be a number of seconds, got {type(t).__name__} {t!r}")
        t = float(t)
        if not np.isfinite(t) or abs(t) > MAX_T:
            raise DataError(f"t must be a finite number of seconds within +-{MAX_T:g} (epoch seconds are fine), "
                            f"got {t}")
        if self._last_t is not None and t <= self._last_t + time_tolerance(t):
            # (a frame within the tolerance of the last is the same moment: its positions would never be read)
            raise DataError(f"frames must come in increasing time: t={t} after t={self._last_t}"
                            + (" (the same moment, within the frame times' tolerance)" if t > self._last_t else ""))
        ids = np.asarray(ids)
        if ids.ndim != 1:
            raise DataError(f"frame at t={t}: ids must be one-dimensional, got shape {ids.shape}")
        n = len(ids)
        if ids.dtype.kind == "f" and not np.isfinite(ids).all():
            raise DataError(f"frame at t={t}: vehicle ids must not be NaN or infinite")
        if ids.dtype.kind not in "iufUSO":
            raise TypeError(f"frame at t={t}: vehicle ids must be integers or strings, got {ids.dtype}")
        if ids.dtype.kind == "O":  # a list of Python objects: all integers or all strings, else no order
            if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in ids):
                try:
                    ids = ids.astype(np.int64)
                except OverflowError:
                    pass  # integers beyond int64 (a 128-bit tracker id): kept as Python ints, still ordered
            elif all(isinstance(v, str) for v in ids):
                ids = ids.astype(str)
            else:
                kinds = sorted({type(v).__name__ for v in ids})
                raise DataError(f"frame at t={t}: vehicle ids must be all integers or all strings, got {kinds}")
        try:
            pos = np.asarray(positions, float)
        except (TypeError, ValueError) as exc:
            raise DataError(f"frame at t={t}: positions are not numbers: {exc}") from exc
        if n == 0 and pos.size == 0:
            pos = pos.reshape(0, 2)  # an empty frame given as []
        if pos.shape != (n, 2):
            raise DataError(f"frame at t={t}: positions must be [n, 2] for {n} ids, got {pos.shape}")
        if len(np.unique(ids)) != n:
            raise DataError(f"duplicate vehicle ids in the frame at t={t}")
        if not np.isfinite(pos).all():
            raise DataError(f"non-finite position in the frame at t={t} (vehicle {ids[~np.isfinite(pos).all(1)][0]})")
        if n and np.abs(pos).max() > MAX_COORD:
            raise DataError(f"frame at t={t}: position beyond {MAX_COORD:g} (vehicle "
                            f"{ids[(np.abs(pos) > MAX_COORD).any(1)][0]}): a corrupt coordinate")
        lens = self._per_vehicle(lengths, n, "lengths", t, float, np.zeros(n))
        if lengths is not None and not (np.isfinite(lens).all() and (lens >= 0).all()):
            raise DataError(f"frame at t={t}: lengths must be finite and >= 0 metres")
        lane_arr = self._per_vehicle(lanes, n, "lanes", t, float, np.zeros(n))
        if lanes is not None and not (np.isfinite(lane_arr).all() and (lane_arr == np.round(lane_arr)).all()
                                      and (lane_arr >= 0).all() and (lane_arr <= MAX_LANE).all()):
            raise DataError(f"frame at t={t}: lanes must be whole numbers from 0 (unknown) to {MAX_LANE}")
        if ego is not None and not (ids == ego).any():
            raise DataError(f"frame at t={t}: the ego vehicle {ego!r} is not among the frame's ids")
        return t, ids, pos, lens, lane_arr.astype(int)

    @staticmethod
    def _per_vehicle(values, n, name, t, dtype, default):
        if values is None:
            return default
        try:
            arr = np.asarray(values, dtype)
        except (TypeError, ValueError) as exc:
            raise DataError(f"frame at t={t}: {name} are not numbers: {exc}") from exc
        if arr.shape != (n,):
            raise DataError(f"frame at t={t}: {name} must be one value per vehicle ({n}), got shape {arr.shape}")
        return arr

    def _forget(self, t: float) -> None:
        # the margins are _history's tolerance: an absence of max_gap that the frame times stretch by a few
        # float64 spacings (epoch seconds) is still one that _history bridges, so the track is kept
        tol = time_tolerance(t)
        keep_after = t - self.horizon - self.max_gap - tol
        for vid in list(self.tracks):
            tr = self.tracks[vid]
            if tr.times[-1] < t - self.max_gap - tol:  # absent for too long: a new track if it returns
                del self.tracks[vid]
                continue
            while len(tr.times) > 1 and tr.times[1] <= keep_after:
                tr.times.popleft()
                tr.xs.popleft()
                tr.ys.popleft()

    def _history(self, t: float, ids) -> tuple[np.ndarray, np.ndarray]:
        """The 5 Hz grid of every current vehicle at once: stored observations padded into [n, L] arrays,
        then one broadcast search and linear interpolation (no per-vehicle numpy calls)."""
        grid = t + np.arange(-(self.hist_steps - 1), 1) * self.dt  # [G]
        trs = [self.tracks[v] for v in ids.tolist()]
        n = len(trs)
        lens = np.fromiter((len(tr.times) for tr in trs), np.int64, n)
        total = int(lens.sum())
        L = int(lens.max())
        rows = np.repeat(np.arange(n), lens)
        cols = np.arange(total) - np.repeat(np.cumsum(lens) - lens, lens)
        ts = np.full((n, L), np.inf)
        xy = np.zeros((n, L, 2))
        ts[rows, cols] = np.fromiter(chain.from_iterable(tr.times for tr in trs), float, total)
        xy[rows, cols, 0] = np.fromiter(chain.from_iterable(tr.xs for tr in trs), float, total)
        xy[rows, cols, 1] = np.fromiter(chain.from_iterable(tr.ys for tr in trs), float, total)
        tol = time_tolerance(t)
        j = (ts[:, None, :] < grid[None, :, None] - tol).sum(-1)  # [n, G] first observation at/after
        cnt = lens[:, None]
        hi = np.minimum(j, cnt - 1)
        lo = np.maximum(j - 1, 0)
        r = np.arange(n)[:, None]
        t_hi, t_lo = ts[r, hi], ts[r, lo]
        exact = (j < cnt) & (np.abs(t_hi - grid) <= tol)
        inside = (j > 0) & (j < cnt) & (t_hi - t_lo <= self.max_gap + tol)
        mask = exact | inside
        w = np.where(inside & ~exact, (grid - t_lo) / np.where(t_hi > t_lo, t_hi - t_lo, 1.0), 1.0)
        hist = xy[r, lo] + w[..., None] * (xy[r, hi] - xy[r, lo])
        hist = np.where(exact[..., None], xy[r, hi], hist)
        return hist, mask
