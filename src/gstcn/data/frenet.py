"""A lane-aligned road frame for curved roads (Frenet): lon = arc length along the road, lat = signed
offset to its right, exactly invertible back to the source coordinates.

The reference line of one direction of travel is the left edge of its leftmost lanes (the lane-1
lanelets' left bounds), so lat = 0 on the leftmost lane boundary as in the rigid frame and NGSIM's
Local_X. It is built from the lanelets alone: their left-bound points are ordered along the direction's
chord, the leftmost point kept every ``BIN`` metres, smoothed over ``SMOOTH`` metres and interpolated by a
cubic spline through knots every ``KNOT`` metres (parameter = arc length of the knot polyline, so lon is
metres along the road up to the spline's tiny deviation from its chords). Beyond the ends the line goes
on straight along the end tangents.

source -> road: the foot point on the line by Newton's method from the nearest of dense samples (unique
while |lat| is below the radius of curvature, hundreds of metres on freeways and MONA's ring road);
road -> source: C(lon) + lat n(lon), closed form. Covariances go to the source through the local
Jacobian at the predicted mean.
"""
from __future__ import annotations

import numpy as np

BIN = 2.0  # m: resolution of the left-edge polyline along the road
SMOOTH = 10.0  # m: moving-average window that removes lanelet kinks
KNOT = 5.0  # m between spline knots


class FrenetTransform:
    kind = "frenet"

    def __init__(self, knots: np.ndarray, front_bumper: bool = False, units: str = "m",
                 axes: tuple[str, str] = ("x", "y")):
        from scipy.interpolate import CubicSpline
        from scipy.spatial import cKDTree

        self.knots = np.asarray(knots, float)
        if self.knots.ndim != 2 or self.knots.shape[1] != 2 or len(self.knots) < 2:
            raise ValueError(f"a Frenet reference line needs at least 2 knots [k, 2], got {self.knots.shape}")
        self.front_bumper, self.units, self.axes = front_bumper, units, tuple(axes)
        seg = np.linalg.norm(np.diff(self.knots, axis=0), axis=1)
        if (seg <= 0).any():
            raise ValueError("Frenet reference line: two consecutive knots coincide")
        self.s = np.r_[0.0, np.cumsum(seg)]
        self.length = float(self.s[-1])
        self.curve = CubicSpline(self.s, self.knots, bc_type="natural") if len(self.knots) > 2 else None
        grid = np.linspace(0.0, self.length, max(2, int(self.length / 0.5) + 1))
        self._grid = grid
        self._tree = cKDTree(self._eval(grid, 0))

    # ---------------------------------------------------------------- the curve, extended straight beyond its ends
    def _eval(self, u: np.ndarray, nu: int) -> np.ndarray:
        u = np.asarray(u, float)
        if self.curve is None:  # two knots: a straight line
            t = (self.knots[1] - self.knots[0]) / self.length
            return self.knots[0] + u[..., None] * t if nu == 0 else (np.broadcast_to(t, u.shape + (2,)).copy()
                                                                    if nu == 1 else np.zeros(u.shape + (2,)))
        inside = self.curve(np.clip(u, 0.0, self.length), nu)
        lo, hi = u < 0, u > self.length
        if nu == 0:
            t0, t1 = self.curve(0.0, 1), self.curve(self.length, 1)
            inside[lo] = self.curve(0.0) + u[lo][:, None] * t0
            inside[hi] = self.curve(self.length) + (u[hi][:, None] - self.length) * t1
        elif nu == 1:
            inside[lo], inside[hi] = self.curve(0.0, 1), self.curve(self.length, 1)
        else:
            inside[lo | hi] = 0.0
        return inside

    def _normal(self, u: np.ndarray) -> np.ndarray:
        t = self._eval(u, 1)
        t = t / np.linalg.norm(t, axis=-1, keepdims=True)
        return np.stack([t[..., 1], -t[..., 0]], -1)  # to the right of the direction of travel

    # ---------------------------------------------------------------- the transform interface (as SourceTransform)
    def source_to_road(self, xy: np.ndarray, length: np.ndarray | float = 0.0) -> np.ndarray:
        p = np.asarray(xy, float)
        flat = p.reshape(-1, 2)
        _, k = self._tree.query(flat)
        u = self._grid[k].copy()
        for _ in range(30):  # Newton on (C(u) - p) . C'(u) = 0
            c, d1, d2 = self._eval(u, 0), self._eval(u, 1), self._eval(u, 2)
            r = c - flat
            f = (r * d1).sum(-1)
            df = (d1 * d1).sum(-1) + (r * d2).sum(-1)
            step = f / np.where(np.abs(df) > 1e-12, df, 1e-12)
            u = u - step
            if np.abs(step).max(initial=0.0) < 1e-11:
                break
        lat = ((flat - self._eval(u, 0)) * self._normal(u)).sum(-1)
        road = np.stack([u, lat], -1).reshape(p.shape)
        if self.front_bumper:
            road[..., 0] -= np.asarray(length, float) / 2.0
        return road

    def road_to_source(self, road: np.ndarray, length: np.ndarray | float = 0.0) -> np.ndarray:
        r = np.array(road, float, copy=True)
        if self.front_bumper:
            r[..., 0] += np.asarray(length, float) / 2.0
        return self._eval(r[..., 0], 0) + r[..., 1:2] * self._normal(r[..., 0])

    def jacobian(self, road: np.ndarray, eps: float = 1e-4) -> np.ndarray:
        """d source / d (lon, lat) at road points [..., 2] -> [..., 2, 2] (central differences)."""
        r = np.asarray(road, float)
        cols = []
        for k in range(2):
            e = np.zeros(2)
            e[k] = eps
            cols.append((self.road_to_source(r + e) - self.road_to_source(r - e)) / (2 * eps))
        return np.stack(cols, -1)

    def cov_to_source(self, cov: np.ndarray, road: np.ndarray | None = None) -> np.ndarray:
        """Covariances [..., 2, 2] in road metres -> source units, through the Jacobian at ``road`` (the
        means [..., 2]; required: the map is not linear)."""
        if road is None:
            raise ValueError("a Frenet frame maps covariances through the Jacobian at the mean: give road=")
        J = self.jacobian(road)
        return J @ np.asarray(cov, float) @ np.swapaxes(J, -1, -2)

    def same_as(self, other) -> bool:
        return isinstance(other, FrenetTransform) and self.knots.shape == other.knots.shape and \
            np.allclose(self.knots, other.knots, atol=1e-9) and self.front_bumper == other.front_bumper

    def to_dict(self) -> dict:
        return {"kind": self.kind, "knots": self.knots.tolist(), "front_bumper": self.front_bumper,
                "units": self.units, "axes": list(self.axes)}

    @classmethod
    def from_dict(cls, d: dict) -> FrenetTransform:
        return cls(np.asarray(d["knots"], float), bool(d["front_bumper"]), d["units"], tuple(d["axes"]))


def _densify(line: np.ndarray, step: float = 0.5) -> np.ndarray:
    line = np.asarray(line, float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]
    at = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
    return np.stack([np.interp(at, s, line[:, 0]), np.interp(at, s, line[:, 1])], -1)


def reference_line(bounds: list, direction: np.ndarray) -> np.ndarray:
    """Knots of the left road edge from the lane bound polylines (list of [P, 2]) of one direction of
    travel and its chord direction (unit [2]). Every bound is resampled every 0.5 m first, so each bin
    along the road holds points of every bound that passes it and its leftmost point is the edge."""
    u = np.asarray(direction, float)
    normal = np.array([u[1], -u[0]])
    pts = np.concatenate([_densify(b) for b in bounds])
    along, across = pts @ u, pts @ normal
    b = np.floor((along - along.min()) / BIN).astype(np.int64)
    order = np.lexsort((across, b))  # per bin, leftmost first
    first = order[np.r_[True, b[order][1:] != b[order][:-1]]]
    edge = pts[first]
    edge = edge[np.argsort(edge @ u)]
    if len(edge) >= 3:
        w = max(1, int(round(SMOOTH / BIN)))
        pad = np.r_[np.repeat(edge[:1], w, 0), edge, np.repeat(edge[-1:], w, 0)]
        kernel = np.ones(2 * w + 1) / (2 * w + 1)
        smooth = np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(2)], -1)
        smooth[0], smooth[-1] = edge[0], edge[-1]
        edge = smooth
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(edge, axis=0), axis=1))]
    if s[-1] < 1e-6:
        raise ValueError("the lanes have no length; cannot build a road frame along them")
    at = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / KNOT)) + 1))
    knots = np.stack([np.interp(at, s, edge[:, 0]), np.interp(at, s, edge[:, 1])], -1)
    return knots[np.r_[True, np.linalg.norm(np.diff(knots, axis=0), axis=1) > 1e-9]]
