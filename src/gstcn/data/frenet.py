"""A lane-aligned road frame for curved roads (Frenet): lon = arc length along the road, lat = signed
offset to its right, exactly invertible back to the source coordinates.

The reference line of one direction of travel is the centre line of one of its lanes (``lane_frame``: a
chain of lanelets that follow each other, straightest at forks; of the near-longest chains the one the
other lanes run parallel to, ``parallel_lane``, or the longest, ``longest_lane``), interpolated by a cubic
spline through knots every ``KNOT`` metres (parameter = arc length of the knot polyline, so lon is metres
along the road up to the spline's tiny deviation from its chords). Beyond the ends the line goes on
straight along the end tangents. lat is shifted (``lat_offset``) so that the leftmost lane boundary's
smallest offset is 0, as in the rigid frame and NGSIM's Local_X. Tried and dropped: the left edge of the
leftmost lanes (it jumps where lanes branch off: constant-velocity errors on MONA-East tripled) and the
median of all lane centres (smooth but drifts 2.7 m against the lanes where lanes are added).

source -> road: the foot point on the line by Newton's method from the nearest of dense samples (unique
while |lat| is below the radius of curvature, hundreds of metres on freeways and MONA's ring road);
road -> source: C(lon) + lat n(lon), closed form. Covariances go to the source through the local
Jacobian at the predicted mean.
"""
from __future__ import annotations

import numpy as np

KNOT = 5.0  # m between spline knots


class FrenetTransform:
    kind = "frenet"

    def __init__(self, knots: np.ndarray, front_bumper: bool = False, units: str = "m",
                 axes: tuple[str, str] = ("x", "y"), lat_offset: float = 0.0):
        from scipy.interpolate import CubicSpline
        from scipy.spatial import cKDTree

        self.knots = np.asarray(knots, float)
        if self.knots.ndim != 2 or self.knots.shape[1] != 2 or len(self.knots) < 2:
            raise ValueError(f"a Frenet reference line needs at least 2 knots [k, 2], got {self.knots.shape}")
        self.front_bumper, self.units, self.axes = front_bumper, units, tuple(axes)
        self.lat_offset = float(lat_offset)  # road lat = offset from the reference line + lat_offset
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
        ok = np.isfinite(flat).all(-1)  # missing points (NaN) stay missing, as in the rigid frame
        road = np.full(flat.shape, np.nan)
        if ok.any():
            road[ok] = self._project(flat[ok])
        road = road.reshape(p.shape)
        if self.front_bumper:
            road[..., 0] -= np.asarray(length, float) / 2.0
        return road

    def _project(self, flat: np.ndarray) -> np.ndarray:
        """Finite source points [M, 2] -> (lon, lat) [M, 2]: the foot point on the line, by Newton."""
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
        lat = ((flat - self._eval(u, 0)) * self._normal(u)).sum(-1) + self.lat_offset
        return np.stack([u, lat], -1)

    def road_to_source(self, road: np.ndarray, length: np.ndarray | float = 0.0) -> np.ndarray:
        r = np.array(road, float, copy=True)
        if self.front_bumper:
            r[..., 0] += np.asarray(length, float) / 2.0
        return self._eval(r[..., 0], 0) + (r[..., 1:2] - self.lat_offset) * self._normal(r[..., 0])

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
            np.allclose(self.knots, other.knots, atol=1e-9) and self.front_bumper == other.front_bumper and \
            abs(self.lat_offset - other.lat_offset) < 1e-9

    def to_dict(self) -> dict:
        return {"kind": self.kind, "knots": self.knots.tolist(), "front_bumper": self.front_bumper,
                "units": self.units, "axes": list(self.axes), "lat_offset": self.lat_offset}

    @classmethod
    def from_dict(cls, d: dict) -> FrenetTransform:
        return cls(np.asarray(d["knots"], float), bool(d["front_bumper"]), d["units"], tuple(d["axes"]),
                   float(d.get("lat_offset", 0.0)))


def densify(line: np.ndarray, step: float = 0.5) -> np.ndarray:
    """The polyline ``line`` [P, 2] resampled evenly along its length, at most ``step`` apart."""
    line = np.asarray(line, float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))]
    at = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
    return np.stack([np.interp(at, s, line[:, 0]), np.interp(at, s, line[:, 1])], -1)


def lane_chains(lanelets) -> list[np.ndarray]:
    """Centre lines [P, 2] of the chains of lanelets that follow each other (successor links, taking at every
    fork the successor that continues straightest), one from every lanelet without a predecessor: each one
    real lane, drawn smooth by the map."""
    by_id = {ll.lanelet_id: ll for ll in lanelets}

    def heading(line, end):
        d = line[-1] - line[-2] if end else line[1] - line[0]
        return d / max(np.linalg.norm(d), 1e-12)

    lines = []
    starts = sorted(k for k, ll in by_id.items() if not any(p in by_id for p in ll.predecessor)) or [min(by_id)]
    for start in starts:  # (a ring of lanelets has no start: it is followed from its smallest id)
        chain, seen = [by_id[start]], {start}
        while True:
            nxt = [by_id[k] for k in chain[-1].successor if k in by_id and k not in seen]
            if not nxt:
                break
            h = heading(chain[-1].center_vertices, True)
            step = max(nxt, key=lambda ll: float(np.dot(h, heading(ll.center_vertices, False))))
            chain.append(step)
            seen.add(step.lanelet_id)
        lines.append(np.concatenate([c.center_vertices if i == 0 else c.center_vertices[1:]
                                     for i, c in enumerate(chain)]))
    return lines


def _length(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def longest_lane(lanelets) -> np.ndarray:
    """Centre line [P, 2] of the longest chain of lanelets (``lane_chains``)."""
    return max(lane_chains(lanelets), key=_length)


def misalignment(tf: FrenetTransform, lanelets) -> float:
    """How far the lanelet bounds (left and right of every lanelet) run against the frame ``tf``: the mean
    |d lat / d lon| along them, weighted by length. ~0 where the lanes run beside the reference line;
    a lane that really bends away (a ramp) adds the same to every frame."""
    lat = lon = 0.0
    for ll in lanelets:
        for bound in (ll.left_vertices, ll.right_vertices):
            step = np.abs(np.diff(tf.source_to_road(densify(bound, 1.0)), axis=0))
            lon, lat = lon + step[:, 0].sum(), lat + step[:, 1].sum()
    return float(lat / max(lon, 1e-12))


def parallel_lane(lanelets, min_share: float = 0.9) -> np.ndarray:
    """Centre line [P, 2] of the chain the other lanes run parallel to best: of the chains at least
    ``min_share`` as long as the longest, the one of least ``misalignment``. The longest chain is often an
    auxiliary lane a metre longer than the mainline lanes but not parallel to them (on 7 of the 18 shared
    NGSIM US-101 files the bounds run twice as much against it as against the best other chain), so in its
    frame a driver who keeps a mainline lane shows a lateral motion of metres."""
    lines = lane_chains(lanelets)
    longest = max(_length(line) for line in lines)
    candidates = [line for line in lines if _length(line) >= min_share * longest]
    return min(candidates, key=lambda line: misalignment(_frame_along(line), lanelets))


def _frame_along(line: np.ndarray) -> FrenetTransform:
    """The frame (lat offset 0) whose reference line is the centre line ``line`` [P, 2]."""
    if _length(line) < 1e-6:
        raise ValueError("the lanes have no length; cannot build a road frame along them")
    # evenly spaced first, so the knots are evenly spaced too
    return FrenetTransform(densify(densify(line, 1.0), KNOT))


REFERENCES = {"parallel": parallel_lane, "longest": longest_lane}


def lane_frame(lanelets, bounds: list, reference: str = "longest") -> FrenetTransform:
    """The lane-aligned frame along a reference lane (``parallel_lane`` or ``longest_lane``), lat shifted so
    the leftmost lane boundary's smallest offset is 0."""
    tf = _frame_along(REFERENCES[reference](lanelets))
    tf.lat_offset = -float(tf.source_to_road(np.concatenate([densify(b) for b in bounds]))[:, 1].min())
    return tf
