"""The scene contract: what a model was trained to read and write, carried with it everywhere.

``gstcn prepare`` writes a :class:`SceneSpec` into the prepared dataset; training copies it into the run's
``config.json`` and every checkpoint; ``gstcn export`` puts it into the exported file's metadata; and every
consumer (evaluation, predict, the online predictor, replay, bench, the CV filter) reads it back from the
model or the file instead of assuming 3 s / 5 s at 5 Hz. The defaults below are the paper's and the only
place those numbers are written.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields

# The coordinate convention and the output parameterisation this code reads and writes. A spec that names
# another one was made by an incompatible version and is refused rather than silently misread.
MODEL_FRAME = "road-centre-t0"  # metres; x along the direction of travel (lon), y to its right (lat);
#                                 origin = the scene's centre vehicle at t0
OUTPUT_PARAMS = "mu_x,mu_y,sigma_x,sigma_y,rho"  # per vehicle and future point, metres (rho unitless)
LANE_WIDTH = 3.66  # m (12 ft, the NGSIM lanes): where a lane must be assumed (grids, lane changes, figures)
# A scene's vehicles in canonical order (``data.scenes.canonical_order``): GSTCN's TDE convolves over
# neighbouring vehicle indices, so a model reads them in the order it was trained in (13% worse on the
# US-101 test split front to rear across lanes when trained by lane: docs/results/vehicle-order/).
ORDERS = ("lane", "longitudinal")


@dataclass(frozen=True)
class SceneSpec:
    hz: float = 5.0  # samples per second of the history and the future
    hist_steps: int = 16  # history points, the last one at t0 (3 s + t0 at 5 Hz)
    fut_steps: int = 25  # future points after t0 (5 s at 5 Hz)
    lon_range: float = 100.0  # m: a scene's members lie within +- this of the centre vehicle at t0
    adjacent_lanes: int = 1  # ... and in its lane or this many on each side (specs written before: 1)
    lateral_range: float = 5.5  # m: ... or within this laterally where a lane is unknown (0)
    order: str = "lane"  # the canonical vehicle order (ORDERS); specs written before it existed were "lane"
    frame: str = MODEL_FRAME
    params: str = OUTPUT_PARAMS

    def __post_init__(self):
        if not (self.hz > 0):
            raise ValueError(f"scene spec: rate must be positive, got {self.hz} Hz")
        if self.hist_steps < 3:
            raise ValueError(f"scene spec: at least 3 history points are needed (t0 and 0.4 s of velocity), "
                             f"got {self.hist_steps}")
        if self.fut_steps < 1:
            raise ValueError(f"scene spec: at least 1 future point is needed, got {self.fut_steps}")
        if self.order not in ORDERS:
            raise ValueError(f"scene spec: unknown vehicle order {self.order!r}; use one of {', '.join(ORDERS)}")
        if self.frame != MODEL_FRAME or self.params != OUTPUT_PARAMS:
            raise ValueError(f"scene spec: frame {self.frame!r} / outputs {self.params!r} are not the ones this "
                             f"version of gstcn uses ({MODEL_FRAME!r} / {OUTPUT_PARAMS!r})")

    @classmethod
    def from_seconds(cls, hist_seconds: float, fut_seconds: float, hz: float | None = None,
                     lon_range: float | None = None) -> SceneSpec:
        hz = cls.hz if hz is None else hz
        return cls(hz=hz, hist_steps=int(round(hist_seconds * hz)) + 1, fut_steps=int(round(fut_seconds * hz)),
                   lon_range=cls.lon_range if lon_range is None else lon_range)

    @property
    def dt(self) -> float:
        """Seconds between two points."""
        return 1.0 / self.hz

    @property
    def hist_seconds(self) -> float:
        return (self.hist_steps - 1) / self.hz

    @property
    def fut_seconds(self) -> float:
        return self.fut_steps / self.hz

    @property
    def horizon_steps(self) -> list[int]:
        """Future points (1-based) that fall on whole seconds: where RMSE is reported (5, 10, ... at 5 Hz)."""
        return [s for s in range(1, self.fut_steps + 1) if abs(s / self.hz - round(s / self.hz)) < 1e-9]

    @property
    def horizons_s(self) -> list[float]:
        return [s / self.hz for s in self.horizon_steps]

    def step_at(self, seconds: float) -> int | None:
        """0-based future index of the point ``seconds`` after t0, or None where the future is shorter."""
        k = int(round(seconds * self.hz))
        return k - 1 if 1 <= k <= self.fut_steps and abs(k / self.hz - seconds) < 1e-9 else None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SceneSpec:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SceneSpec:
        return cls.from_dict(json.loads(text))


DEFAULT_SPEC = SceneSpec()


def spec_of(model) -> SceneSpec:
    """The spec a predictor was built for: the one it carries (``build_model``/``load_model`` attach it,
    exported runners read it from the file), else the one its config implies at the default rate."""
    spec = getattr(model, "spec", None)
    if isinstance(spec, SceneSpec):
        return spec
    cfg = getattr(model, "cfg", None)
    if cfg is not None and hasattr(cfg, "hist_steps") and hasattr(cfg, "fut_steps"):
        return SceneSpec(hist_steps=cfg.hist_steps, fut_steps=cfg.fut_steps)
    return DEFAULT_SPEC
