"""Causal spread adaptation: a predictor's ellipses recalibrated from its own errors seen so far.

Why: a model's spread is learned from its training scenes' tracker and traffic. On another site both
differ, and they drift within a recording (MONA-East's 68% ellipses at 1 s hold 69-71% in its first 10
files and 75-76% in the other 20; README, "Results on real scenes never seen in training"), so no number
fixed before a site is seen can hold its ellipses within a few points. A predictor in a vehicle sees, a
few seconds after each prediction, where each vehicle went: its own errors at every future step, on the
road it drives on, from the tracker it is fed by. ``SpreadAdapter`` keeps them and recalibrates.

The method (``docs/results/adapt-spread/prereg.md``, fixed before it was scored): per future step, a window
of the latest squared Mahalanobis distances d2 of the true positions under the model's own covariance.
Once every step holds ``min_points``, each step's predictive distribution becomes the bivariate Student-t
whose 68% and 95% ellipses hold exactly 68% and 95% of its window: split-conformal regions at the two
levels joined into one t (``t_from_quantiles``), so that NLL, samples and every other level follow from
it. The means are the model's. Points that resolve at the same moment enter the window in a seeded random
order, so that a full window holds a random part of them rather than the tail of the scene order.

``stream_moments`` puts a split's scenes in time order for an evaluation that only ever uses truth already
seen: a prediction made at t0 enters the window of its step s (s = 1..F) at t0 + s steps. It scores every
vehicle of every scene, as the metrics do, so a vehicle-moment that is a member of several scenes enters a
window once per scene; online each vehicle-moment enters once per call.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ConfigError
from .metrics import COVERAGE_LEVELS

WINDOW = 2000  # resolved points per future step
MIN_POINTS = 200  # per step, before the model's own spread is replaced
DOF_BOUNDS = (2.05, 2 + math.exp(6.0))  # as the trained t's (models.common.StudentDof): 2.05 .. 405


def t_radius2(level: float, dof: float) -> float:
    """Squared Mahalanobis radius (under the covariance) of the bivariate t's ``level`` ellipse
    (``gaussian.ellipse_radius2`` for one float dof)."""
    return (dof - 2) * ((1.0 - level) ** (-2.0 / dof) - 1)


def _ratio(level_lo: float, level_hi: float, dof):
    """R_hi / R_lo of the t's two ellipses (``t_radius2``): for 68% / 95% 8.63 at dof 2.05, falling to 2.64 at
    dof 405 (the Gaussian's 2.63)."""
    return t_radius2(level_hi, dof) / t_radius2(level_lo, dof)


def t_from_quantiles(q_lo, q_hi, levels=COVERAGE_LEVELS):
    """(covariance scale c, dof v) of the bivariate t whose ``levels`` ellipses have squared radii q_lo, q_hi
    under the covariance times c (floats, or arrays of them: one t per element). The ratio of the two radii
    fixes v; where it lies beyond either end of the family, v takes that bound and c matches the lower
    level. v by bisection on log(v - 2), vectorised (45 halvings)."""
    lo, hi = levels
    q_lo, q_hi = np.asarray(q_lo, np.float64), np.asarray(q_hi, np.float64)
    if not ((q_lo > 0).all() and (q_hi > q_lo).all()):
        raise ValueError(f"quantiles {q_lo}, {q_hi}: need 0 < q_lo < q_hi")
    target = q_hi / q_lo
    a, b = np.full(target.shape, math.log(DOF_BOUNDS[0] - 2)), np.full(target.shape, math.log(DOF_BOUNDS[1] - 2))
    for _ in range(45):  # the ratio falls with v: keep the root between a and b (to 3e-13 of log(v - 2))
        mid = (a + b) / 2
        above = _ratio(lo, hi, 2 + np.exp(mid)) > target
        a, b = np.where(above, mid, a), np.where(above, b, mid)
    v = np.clip(2 + np.exp((a + b) / 2), *DOF_BOUNDS)
    v = np.where(target >= _ratio(lo, hi, DOF_BOUNDS[0]), DOF_BOUNDS[0],  # beyond the family's ends: its bounds
                 np.where(target <= _ratio(lo, hi, DOF_BOUNDS[1]), DOF_BOUNDS[1], v))
    c = q_lo / t_radius2(lo, v)
    return (float(c), float(v)) if c.ndim == 0 else (c, v)


def t_nll(d2: np.ndarray, log_c: float, x: float) -> float:
    """Mean NLL (terms free of the parameters left out) of points d2 under the bivariate t with covariance
    scale exp(log_c) and dof 2 + exp(x) (``training.calibrate.dof_nll`` with a scale)."""
    c, v = math.exp(log_c), 2 + math.exp(x)
    return float(log_c + math.log((v - 2) / v) + (v / 2 + 1) * np.mean(np.log1p(d2 / (c * (v - 2)))))


def t_by_likelihood(d2: np.ndarray, start: tuple[float, float] = (1.0, 3.0)) -> tuple[float, float]:
    """(covariance scale c, dof v) of the bivariate t that maximises the likelihood of the points d2 (squared
    Mahalanobis distances under the unscaled covariance), v within ``DOF_BOUNDS``."""
    from scipy.optimize import minimize

    d2 = np.maximum(np.asarray(d2, np.float64), 1e-12)
    lo, hi = math.log(DOF_BOUNDS[0] - 2), math.log(DOF_BOUNDS[1] - 2)
    x0 = [math.log(start[0]), min(max(math.log(start[1] - 2), lo), hi)]
    r = minimize(lambda z: t_nll(d2, z[0], z[1]), x0, method="L-BFGS-B", bounds=[(-20.0, 20.0), (lo, hi)])
    return math.exp(r.x[0]), 2 + math.exp(r.x[1])


METHODS = ("quantiles", "likelihood")  # how a window becomes a t (docs/results/adapt-spread/prereg.md)


class SpreadAdapter:
    """Per future step, the latest ``window`` resolved d2 (a ring buffer each) and the t (scale, dof) fitted
    to them: by ``method`` "quantiles" (its 68% / 95% ellipses hold 68% / 95% of the window) or
    "likelihood" (maximum likelihood)."""

    def __init__(self, fut_steps: int, window: int = WINDOW, min_points: int = MIN_POINTS, seed: int = 0,
                 levels=COVERAGE_LEVELS, method: str = "quantiles", refit_every: int = 0):
        """``refit_every``: refit only once that many points (all steps together) have come in since the last
        fit (0: whenever any has); an online predictor calling at 10 Hz adds a few dozen per call, and a
        likelihood fit of 25 windows takes tens of milliseconds."""
        if not 1 <= min_points <= window:
            raise ConfigError(f"adaptive spread: min_points {min_points} must be between 1 and the window {window}")
        if method not in METHODS:
            raise ConfigError(f"adaptive spread: method {method!r}; choose from {', '.join(METHODS)}")
        self.method, self.refit_every, self._new = method, int(refit_every), 0
        self.window, self.min_points, self.levels = int(window), int(min_points), tuple(levels)
        self.buf = np.zeros((fut_steps, self.window))
        self.count = np.zeros(fut_steps, np.int64)  # points held per step (at most the window)
        self.head = np.zeros(fut_steps, np.int64)  # where the next point goes
        self.rng = np.random.default_rng(seed)
        self._fit = None  # (scale [F], dof [F]) of the windows as they are, None until refitted
        self._last = None  # the last likelihood fit per step, (scale, dof)

    def add(self, step: int, d2: np.ndarray) -> None:
        """Points of future step ``step`` (0-based) whose truth has now been seen; NaN (no truth) dropped."""
        d2 = np.asarray(d2, np.float64).ravel()
        d2 = self.rng.permutation(d2[np.isfinite(d2)])[-self.window:]
        if not len(d2):
            return
        at = (self.head[step] + np.arange(len(d2))) % self.window
        self.buf[step, at] = d2
        self.head[step] = (self.head[step] + len(d2)) % self.window
        self.count[step] = min(self.window, self.count[step] + len(d2))
        self._new += len(d2)
        if self._fit is None or self._new >= self.refit_every:
            self._fit = None

    def window_of(self, step: int) -> np.ndarray:
        """The points step ``step`` holds (in no particular order)."""
        return self.buf[step, :self.count[step]]

    @property
    def ready(self) -> bool:
        return bool((self.count >= self.min_points).all())

    def fit(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(scale [F], dof [F]) of each step's window, or None until every step holds ``min_points``."""
        if not self.ready:
            return None
        if self._fit is not None:
            return self._fit
        self._new = 0
        if self.method == "likelihood":
            prev = self._last if self._last is not None else [(1.0, 3.0)] * len(self.buf)
            fits = [t_by_likelihood(self.window_of(s), prev[s]) for s in range(len(self.buf))]
            self._last = fits  # the next refit starts from these (the windows move a little between refits)
            self._fit = tuple(np.array(v) for v in zip(*fits))
        else:
            q = _row_quantiles(self.buf, self.count, self.levels)
            q_lo = np.maximum(q[0], 1e-12)
            self._fit = t_from_quantiles(q_lo, np.maximum(q[1], q_lo * (1 + 1e-9)), self.levels)
        return self._fit

    def apply(self, params: torch.Tensor, dof: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The predictive distribution to use for ``params`` [..., F, 5] of a model with ``dof`` [F] (None:
        Gaussian): the windows' t (sigmas times sqrt(scale), the fitted dof) once ready, else as given."""
        fit = self.fit()
        if fit is None:
            return params, dof
        scale, v = fit
        s = torch.as_tensor(np.sqrt(scale), dtype=params.dtype, device=params.device)
        out = params.clone()
        out[..., 2] = out[..., 2] * s
        out[..., 3] = out[..., 3] * s
        return out, torch.as_tensor(v, dtype=torch.float64)

    def record(self) -> dict:
        """What the adapter holds now (for a report): window sizes and the fitted scale and dof per step."""
        fit = self.fit()
        rec = {"method": self.method, "window": self.window, "min_points": self.min_points,
               "points": self.count.tolist()}
        if fit is not None:
            rec["scale"] = np.round(fit[0], 4).tolist()
            rec["dof"] = np.round(fit[1], 4).tolist()
        return rec


def _row_quantiles(buf: np.ndarray, count: np.ndarray, levels) -> np.ndarray:
    """[levels, rows]: each row's quantiles over its first count[row] values, as ``np.quantile`` (linear)
    gives them, for all rows in one sort."""
    if (count == count[0]).all():  # every window as full (always, once they are)
        return np.quantile(buf[:, :count[0]], levels, axis=1)
    xs = np.sort(np.where(np.arange(buf.shape[1])[None] < count[:, None], buf, np.inf), axis=1)
    r = np.arange(len(buf))
    out = []
    for q in levels:
        pos = q * (count - 1)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, count - 1)
        out.append(xs[r, lo] + (pos - lo) * (xs[r, hi] - xs[r, lo]))
    return np.stack(out)


@dataclass
class AdaptSpread:
    """The settings of ``--adapt-spread`` (evaluate and replay): ``adapter`` makes a fresh ``SpreadAdapter``
    with them for each predictor and stream."""
    window: int = WINDOW
    min_points: int = MIN_POINTS
    method: str = "quantiles"  # METHODS
    refit_every: int = 0

    def adapter(self, fut_steps: int, seed: int = 0) -> "SpreadAdapter":
        return SpreadAdapter(fut_steps, self.window, self.min_points, seed, method=self.method,
                             refit_every=self.refit_every)


def natural_key(name: str):
    """'C-DEU_MONAEast-2_80_T-159' before 'C-DEU_MONAEast-2_160_T-239': digits compared as numbers."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", str(name))]


@dataclass
class Moment:
    rank: int  # the recording group's place in the stream
    frame: int  # 10 Hz frame on the group's time axis
    scenes: np.ndarray  # indices into the dataset, the scenes with t0 at this moment


def stream_moments(ds, idx) -> list[Moment]:
    """The scenes ``idx`` of ``ds`` in time order, one ``Moment`` per t0: recordings that share
    vehicle-moments on their common time axis (``SceneDataset.recording_groups``); groups one after
    another, in the natural order of their first recording's name (time order for files named by their
    frames, as MONA's are)."""
    idx = np.asarray(idx, np.int64)
    group, offset = ds.recording_groups()
    first = {}
    for r, g in enumerate(group):
        first.setdefault(int(g), []).append(ds.recordings[r])
    order = sorted(first, key=lambda g: natural_key(min(first[g], key=natural_key)))
    rank_of = {g: i for i, g in enumerate(order)}
    rank = np.array([rank_of[int(g)] for g in group[ds.sc_rec[idx]]], np.int64)
    frame = (ds.sc_t0[idx] + offset[ds.sc_rec[idx]]).astype(np.int64)
    keys = np.stack([rank, frame], 1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    return [Moment(int(r), int(f), idx[inv == k]) for k, (r, f) in enumerate(uniq)]


class PendingErrors:
    """Errors of predictions made, waiting for the moment their truth is seen: step s (0-based) of a
    prediction at frame f of a group resolves at frame f + (s + 1) * ``step`` of that group, and every
    error of an earlier group has resolved once the stream is past it."""

    def __init__(self, adapter: SpreadAdapter, step: int):
        self.adapter, self.step, self.items = adapter, int(step), []

    def put(self, rank: int, frame: int, d2: np.ndarray) -> None:
        """d2 [vehicles, F] (NaN: no truth) of the predictions made at (rank, frame)."""
        for s in range(d2.shape[1]):
            self.items.append((rank, frame + (s + 1) * self.step, s, d2[:, s]))

    def release(self, rank: int, frame: int) -> None:
        """Hand the adapter every error seen by (rank, frame)."""
        keep = []
        for it in self.items:
            r, at, s, d2 = it
            if r < rank or (r == rank and at <= frame):
                self.adapter.add(s, d2)
            else:
                keep.append(it)
        self.items = keep
