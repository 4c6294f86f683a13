"""The paper's imperfect-data cases (section IV-G), as transforms of gathered scenes (``collate_scenes``).

Case I (partially missing): of all vehicle history sequences of the evaluated scenes, exactly
``round(0.5 x count)`` are chosen at random; from each, ``round(0.2 x observed points)`` observed points
are deleted at random among its interior points (never its first observed point nor t0, so the gaps are
filled by interpolation, never extrapolation), and the deleted points are filled by cubic Hermite
interpolation (scipy's PCHIP) through the remaining points before prediction. Nothing else changes.

Case II (totally missing): from each scene with at least two vehicles one randomly chosen vehicle other
than the centre one is removed entirely (inputs and evaluation); the other vehicles keep their order.

Both are seeded and do not depend on how scenes are batched: the random choices of a sequence are drawn
from a generator keyed by (seed, scene, vehicle position).
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..data.scenes import keep_vehicles


class CaseOne:
    def __init__(self, sc_n: np.ndarray, indices, seed: int = 0, sequences: float = 0.5, points: float = 0.2):
        self.seed, self.points = seed, points
        indices = np.asarray(indices, np.int64)
        counts = sc_n[indices]
        scene = np.repeat(indices, counts)
        veh = np.concatenate([np.arange(c) for c in counts]) if len(counts) else np.zeros(0, np.int64)
        total = len(scene)
        pick = np.random.default_rng([seed, 1]).choice(total, int(round(sequences * total)), replace=False)
        self.selected = set(zip(scene[pick].tolist(), veh[pick].tolist()))
        self.total_sequences = total
        self.removed_points = 0
        self.observed_points_in_selected = 0

    def __call__(self, g: dict) -> dict:
        hist, mask = g["hist"].copy(), g["hist_mask"].copy()
        T = hist.shape[2]
        tt = np.arange(T, dtype=float)
        for b, s in enumerate(g["scene"].tolist()):
            for n in range(int(g["veh_mask"][b].sum())):
                if (s, n) not in self.selected:
                    continue
                obs = np.flatnonzero(mask[b, n])
                k = int(round(self.points * len(obs)))
                interior = obs[1:-1]  # never the first observed point nor t0 (always the last)
                k = min(k, len(interior))
                self.observed_points_in_selected += len(obs)
                if k == 0:
                    continue
                rng = np.random.default_rng([self.seed, 2, s, n])
                gone = rng.choice(interior, k, replace=False)
                keep = np.setdiff1d(obs, gone)
                f = PchipInterpolator(tt[keep], hist[b, n, keep], axis=0, extrapolate=False)
                hist[b, n, gone] = f(tt[gone])
                self.removed_points += k
        return {**g, "hist": hist, "hist_mask": mask}


def removed_vehicle(seed: int, scene: int, n: int, centre: int) -> int | None:
    """Case II's choice for one scene: a random vehicle other than the centre one (None if alone)."""
    if n < 2:
        return None
    others = [i for i in range(n) if i != centre]
    return others[int(np.random.default_rng([seed, 3, scene]).integers(len(others)))]


class CaseTwo:
    def __init__(self, seed: int = 0):
        self.seed = seed
        self.removed = {}  # scene -> track id removed

    def __call__(self, g: dict) -> dict:
        keep = g["veh_mask"].copy()
        for b, s in enumerate(g["scene"].tolist()):
            r = removed_vehicle(self.seed, s, int(g["veh_mask"][b].sum()), int(g["centre"][b]))
            if r is not None:
                self.removed[s] = int(g["track"][b, r])
                keep[b, r] = False
        return keep_vehicles(g, keep)  # the others close up in their order, the removed one is padding


class SameVehiclesAsCaseTwo:
    """Perfect inputs, but evaluated only on the vehicles Case II keeps (so its Delta isolates the missing
    information, not a change of which vehicles are scored)."""

    def __init__(self, seed: int = 0):
        self.seed = seed

    def __call__(self, g: dict) -> dict:
        g = dict(g)
        fm = g["fut_mask"].copy()
        for b, s in enumerate(g["scene"].tolist()):
            r = removed_vehicle(self.seed, s, int(g["veh_mask"][b].sum()), int(g["centre"][b]))
            if r is not None:
                fm[b, r] = False
        g["fut_mask"] = fm
        return g


class Entering:
    """Not one of the paper's cases: vehicles that entered sensor range during the history. Each vehicle
    other than the centre one, observed at every history point, is chosen with probability ``p``; a chosen
    one keeps only its last k history points (k uniform in 1..T-1), the earlier ones unobserved (filled
    before prediction as the pipeline fills them). Seeded per (seed, scene, vehicle position), so the
    choice does not depend on batching; inputs only, the futures are scored as they are."""

    def __init__(self, p: float, seed: int = 0):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"entering: a probability in [0, 1] is needed, got {p}")
        self.p, self.seed = p, seed
        self.cut = 0  # vehicles cut so far

    def __call__(self, g: dict) -> dict:
        hist, mask = g["hist"].copy(), g["hist_mask"].copy()
        T = mask.shape[2]
        for b, s in enumerate(g["scene"].tolist()):
            for n in range(int(g["veh_mask"][b].sum())):
                if n == int(g["centre"][b]) or not mask[b, n].all():
                    continue
                rng = np.random.default_rng([self.seed, 4, s, n])
                if rng.random() >= self.p:
                    continue
                first = int(rng.integers(1, T))  # index of the first point kept
                mask[b, n, :first] = False
                hist[b, n, :first] = np.nan
                self.cut += 1
        return {**g, "hist": hist, "hist_mask": mask}
