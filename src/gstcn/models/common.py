"""Pieces every learned predictor shares, so that GSTCN and the baselines differ only in their encoders.

All predictors take hist [B, N, T, 2] (metres, relative to the scene origin), hist_mask [B, N, T] and
veh_mask [B, N] and return [B, N, F, 5] = mu_x, mu_y (metres, same frame), sigma_x, sigma_y (m), rho.
"""
from __future__ import annotations

import math
from dataclasses import field

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from ..spec import DEFAULT_SPEC

DISTRIBUTIONS = ("gaussian", "student-t", "student-t-axes", "student-t-vehicle")
DISTRIBUTION_HELP = ("the predictive distribution at each future step: the bivariate Gaussian of the five outputs, "
              "the Student-t with that mean and covariance and learned degrees of freedom per step (heavier "
              "tails: a core narrower than the Gaussian's where the errors have outliers), or student-t-axes: "
              "the same mean and covariance with independent t's along and across (the whitened axes), each "
              "with its own learned degrees of freedom per step, or student-t-vehicle (GSTCN only): the bivariate "
              "t with degrees of freedom predicted per vehicle and step, a per-step learned base plus an offset "
              "from the decoder's features (gaussian.py)")


def option(default, help: str, choices=None, flag: str | None = None):
    """A model-config field that is also a command-line flag (``models/registry.py`` generates the flags
    from these, so a default is written once). ``flag`` renames the flag (``use_gcn`` -> ``--gcn/--no-gcn``)."""
    return field(default=default, metadata={"help": help, "choices": choices, "flag": flag})


def spec_field(name: str):
    """A config field that comes from the data's scene spec (set by training, never a flag)."""
    return field(default=getattr(DEFAULT_SPEC, name), metadata={"spec": name})


# The output and input options every learned predictor has. One flag serves all models and shows the first
# model's help and default, so each is made here once rather than copied into every config.
OUTPUTS = ("cv_residual", "offset")


def output_option():
    return option("cv_residual", "means as offsets from a constant-velocity extrapolation or from the last "
                  "position", choices=OUTPUTS)


def observed_input_option():
    return option(False, "one more input channel: 1 where a history point was observed, 0 where it was filled "
                  "(a vehicle that entered sensor range during the history)", flag="observed-input")


def base_velocity_option():
    return option("own", "velocity of the means' constant-velocity base (cv_residual): the vehicle's own over "
                  "its last 0.4 s (0 where those points were filled), or own-or-neighbours: over its last "
                  "observed 0.4 or 0.2 s, and for a vehicle seen only at t0 its neighbours' (reciprocal-distance "
                  "weighted)", choices=BASE_VELOCITIES)


def distribution_option():
    return option("gaussian", DISTRIBUTION_HELP, choices=DISTRIBUTIONS)


def pos_scale_option():
    return option(10.0, "metres per unit of the network's mean outputs (and position inputs)")


class StudentDof(nn.Module):
    """Degrees of freedom per future step of a Student-t predictive distribution, learned with the model:
    dof_t = 2 + exp(a_t), a_t clamped to [-3, 6] (dof in 2.05 .. 405; above 2 so that the covariance, what
    the five outputs give, exists), starting at dof 10. One number per step by default: the tails' weight as
    a property of the traffic (how often drivers do what their past does not say), the per-vehicle spread
    being the sigmas'. With ``per_vehicle`` (``distribution='student-t-vehicle'``) the model adds an offset
    per vehicle and step to a_t (``forward(offset)``), so that the tails can differ between, say, a vehicle
    among all its neighbours and one whose neighbours are sparse. (The clamp stops the gradient outside its
    bounds; the recipe learns dof 2.7-4.2, far inside them.)"""

    def __init__(self, steps: int, init: float = 10.0, axes: int = 1, per_vehicle: bool = False):
        super().__init__()
        # [F] for the bivariate t, [F, 2] for the independent-axes t (one per whitened axis)
        self.raw = nn.Parameter(torch.full((steps,) if axes == 1 else (steps, axes), math.log(init - 2.0)))
        self.per_vehicle = per_vehicle

    def forward(self, offset: torch.Tensor | None = None) -> torch.Tensor:
        """[F] (or [F, 2]); with ``offset`` [..., F] of a per-vehicle model, [..., F]."""
        raw = self.raw if offset is None else self.raw + offset
        return 2.0 + raw.clamp(-3.0, 6.0).exp()


JITTER_MIN = 0.005  # m: a history quieter than this (or quantised to 0) is taken as this quiet


def history_jitter(hist: torch.Tensor, hist_mask: torch.Tensor) -> torch.Tensor:
    """[B, N]: each vehicle's history jitter, the median of |p[t+1] - 2 p[t] + p[t-1]| (m) over its history
    points observed with both neighbours, clipped below at JITTER_MIN; NaN for a vehicle with no such point.
    The median as a sort and a gather (the lower middle value of an even count, as ``torch.nanmedian``), so
    that traced and exported graphs have it."""
    if hist.shape[2] < 3:  # a history of fewer than three points has no second difference
        return torch.full(hist.shape[:2], float("nan"), dtype=hist.dtype, device=hist.device)
    d2 = torch.linalg.norm(hist[:, :, 2:] - 2 * hist[:, :, 1:-1] + hist[:, :, :-2], dim=-1)
    ok = hist_mask[:, :, 2:] & hist_mask[:, :, 1:-1] & hist_mask[:, :, :-2]
    srt = torch.where(ok, d2, torch.full_like(d2, float("inf"))).sort(dim=-1).values
    n = ok.sum(-1)
    med = srt.gather(-1, ((n - 1).clamp(min=0) // 2).unsqueeze(-1)).squeeze(-1)
    return torch.where(n > 0, med.clamp(min=JITTER_MIN), torch.full_like(med, float("nan")))


def _default_tilt(module, state_dict, prefix, *_):
    """Checkpoints written before the tilt existed have no tilt: slope 0 (the identity)."""
    for name, value in (("slope", module.slope), ("log_ref", module.log_ref)):
        state_dict.setdefault(prefix + name, torch.zeros_like(value))


def _compiling() -> bool:
    """Whether torch.compile is tracing (torch.compiler.is_compiling, torch >= 2.3; pyproject allows 2.1, where
    a compiled graph merely traces the version check)."""
    f = getattr(getattr(torch, "compiler", None), "is_compiling", None)
    return bool(f()) if f is not None else False


class JitterTilt(nn.Module):
    """The calibration of the near horizons by each vehicle's history jitter (``history_jitter``, j): at
    step h the predicted covariance times (j / j_ref)^(2 slope_h), i.e. both sigmas times
    (j / j_ref)^slope_h; a vehicle without a jitter keeps its covariance. Fitted after training on held-out
    windows (``gstcn calibrate --held-out``, ``training.calibrate.fit_tilt``), slope 0 (the identity) until
    then. Why: trackers differ in how much their tracks jitter (NGSIM's US-101 vehicles 0.047 m at the
    median, MONA-Merge's 0.017 m), a jittery track gives the network a noisy velocity whose error grows with the
    horizon while the drivers' own errors take over later; one set of ellipses fitted to both trackers was
    too narrow at 1 s on the one and too wide on the other (docs/results/jitter-tilt/). Change its values
    with ``set`` (or ``load_state_dict``); a write into the buffers in place is noticed too (by their version
    counters) at the next eager call, but not through ``.data`` or a NumPy view, nor by a graph already made:
    a torch.compile'd model may keep the tilt it was compiled with, TorchScript and ONNX files keep theirs."""

    def __init__(self, steps: int):
        super().__init__()
        self.register_buffer("slope", torch.zeros(steps))
        self.register_buffer("log_ref", torch.zeros(()))
        self._register_load_state_dict_pre_hook(_default_tilt, with_module=True)
        self._changed()

    def set(self, slope, log_ref: float) -> JitterTilt:
        """Give the tilt these values (slope [F]; all 0: the identity)."""
        with torch.no_grad():
            self.slope.copy_(torch.as_tensor(slope, dtype=self.slope.dtype))
            self.log_ref.fill_(float(log_ref))
        self._changed()
        return self

    def clear(self) -> JitterTilt:
        """Back to the identity (slope 0): the network's own covariances."""
        return self.set(torch.zeros_like(self.slope), 0.0)

    def _changed(self) -> None:
        self._active = bool((self.slope != 0).any())
        self._values = (self.slope.detach().double().cpu().numpy().copy(), float(self.log_ref))
        self._seen = self._versions()

    def _versions(self):
        try:
            return self.slope, self.slope._version, self.log_ref, self.log_ref._version
        except RuntimeError:  # tensors made under torch.inference_mode keep no version counter: use set()
            return None

    def _refresh(self) -> None:
        """``_changed`` where a buffer was replaced (``.to()``, a new tensor) or written in place since."""
        if _compiling():
            return
        now = self._versions()
        if now is not None and (self._seen is None or now[0] is not self._seen[0] or now[2] is not self._seen[2]
                                or now[1::2] != self._seen[1::2]):
            self._changed()

    @property
    def active(self) -> bool:
        """Whether any slope is set (a Python bool: a traced or compiled graph of an untilted model has no tilt
        in it; torch.compile would break its graph on a tensor's truth)."""
        self._refresh()
        return self._active

    def values(self) -> tuple[np.ndarray, float]:
        """(slope [F] float64, log_ref) as NumPy, for ``apply_tilt``."""
        self._refresh()
        return self._values

    def _load_from_state_dict(self, *args, **kwargs):
        super()._load_from_state_dict(*args, **kwargs)
        self._changed()

    def log_sigma_factor(self, hist: torch.Tensor, hist_mask: torch.Tensor) -> torch.Tensor:
        """[B, N, F]: log of the factor on both sigmas (0 where a vehicle has no jitter)."""
        j = history_jitter(hist, hist_mask)
        lj = torch.where(torch.isnan(j), self.log_ref.expand_as(j), torch.log(j.nan_to_num(1.0)))
        return (lj - self.log_ref).unsqueeze(-1) * self.slope.to(lj.dtype)

    def forward(self, params: torch.Tensor, hist: torch.Tensor, hist_mask: torch.Tensor) -> torch.Tensor:
        """params [..., B, N, F, 5] (a leading maneuver axis allowed) -> the same with the sigmas tilted."""
        if not self.active:
            return params
        f = self.log_sigma_factor(hist, hist_mask).to(params.dtype).exp().unsqueeze(-1)
        return torch.cat([params[..., :2], params[..., 2:4] * f, params[..., 4:]], dim=-1)


def tilt_of(model) -> JitterTilt | None:
    """The model's (or deployed predictor's) jitter tilt where it has one that is set
    (``JitterTilt.active``), else None."""
    t = getattr(model, "jitter_tilt", None)
    return t if isinstance(t, JitterTilt) and t.active else None


def tilt_from(slope, log_ref: float) -> JitterTilt:
    """A ``JitterTilt`` holding the given values (a deployed file's, ``deploy.export.TILT_KEY``)."""
    return JitterTilt(len(slope)).set(slope, log_ref)


def history_jitter_np(hist: np.ndarray, hist_mask: np.ndarray) -> np.ndarray:
    """``history_jitter`` in NumPy, [..., T, 2] / [..., T] -> [...] (the deployed paths' post-step: no torch
    operator, whose thread pool would wake beside the fused kernels' own threads)."""
    if hist.shape[-2] < 3:
        return np.full(hist.shape[:-2], np.nan)
    a = hist[..., 2:, :] - 2 * hist[..., 1:-1, :] + hist[..., :-2, :]
    d2 = np.hypot(a[..., 0], a[..., 1])
    ok = hist_mask[..., 2:] & hist_mask[..., 1:-1] & hist_mask[..., :-2]
    srt = np.sort(np.where(ok, d2, np.inf), axis=-1)
    n = ok.sum(-1)
    med = np.take_along_axis(srt, (np.maximum(n - 1, 0) // 2)[..., None], axis=-1)[..., 0]
    return np.where(n > 0, np.maximum(med, JITTER_MIN), np.nan)


def log_sigma_factor_np(jitter: np.ndarray, slope: np.ndarray, log_ref: float) -> np.ndarray:
    """``JitterTilt.log_sigma_factor`` from the jitters [...] in NumPy -> [..., F]: slope_h (log j - log_ref),
    0 where a vehicle has no jitter (NaN). ``apply_tilt`` and the fit (``training.calibrate``, which doubles it
    for the covariance) read it from here."""
    lj = np.log(jitter, where=~np.isnan(jitter), out=np.full(np.shape(jitter), float(log_ref)))
    return (lj - log_ref)[..., None] * np.asarray(slope)


def apply_tilt(model, params: torch.Tensor, hist, hist_mask) -> torch.Tensor:
    """``params`` [..., F, 5] of the vehicles whose histories are ``hist`` [..., T, 2] / ``hist_mask`` [..., T]
    (scenes [B, N] or a flat [M] of vehicles) with ``model``'s jitter tilt applied where it has one that is set:
    for the deployed paths that assemble their output outside the model's forward (its stages, onnxruntime,
    the fused kernels). In NumPy (``history_jitter_np``): the same factor as ``JitterTilt.forward``."""
    t = tilt_of(model)
    if t is None:
        return params
    h = hist.detach().numpy() if torch.is_tensor(hist) else np.asarray(hist)
    m = hist_mask.detach().numpy() if torch.is_tensor(hist_mask) else np.asarray(hist_mask, dtype=bool)
    out = params.detach().numpy().copy()
    f = np.exp(log_sigma_factor_np(history_jitter_np(h, m), *t.values()))
    out[..., 2:4] *= f[..., None].astype(out.dtype, copy=False)
    return torch.from_numpy(out)


class HasDof:
    """For predictors with the ``distribution`` option: ``dof()`` [F] of a Student-t model ([F, 2] with
    independent axes) (read through
    ``gaussian.dof_of``), None for Gaussians. The model sets ``self.student_dof = make_dof(...)``. A model
    whose dof come per vehicle with each prediction (``forward_dof``) has no ``dof()`` to give: it raises,
    naming the option, so that no path silently treats its predictions as of one t per step."""

    def dof(self) -> torch.Tensor | None:
        if self.student_dof is not None and self.student_dof.per_vehicle:
            raise ConfigError(PER_VEHICLE_UNSUPPORTED)
        return self.student_dof() if self.student_dof is not None else None


PER_VEHICLE_UNSUPPORTED = (
    "this model predicts its Student-t degrees of freedom per vehicle and step (--distribution "
    "student-t-vehicle): training, gstcn evaluate and gstcn predict read them with each prediction "
    "(gaussian.predict_with_dof); this path (export, optimize, the online predictor, calibrate, ensembles, "
    "the scene figures) reads one set per model and supports --distribution student-t and student-t-axes only")


def has_maneuvers(model) -> bool:
    """Whether ``model`` predicts maneuver classes (CS-LSTM-M, GSTCN with ``--maneuvers``): it then trains
    with its own ``training_loss`` (NLL under the true maneuvers + their cross-entropy) and has
    ``forward_modes``."""
    return bool(getattr(getattr(model, "cfg", None), "use_maneuvers", False))


def maneuver_modes(decode, p_lat: torch.Tensor, p_lon: torch.Tensor):
    """Every lateral x longitudinal maneuver of a model with maneuver classes (CS-LSTM-M, GSTCN-M):
    ``decode(lat, lon)`` with class indices shaped like ``p_lat[..., 0]`` gives that maneuver's params; the
    class probabilities p_lat [..., lat_classes], p_lon [..., lon_classes] -> params [M, ...] and
    probabilities [M, ...] (M = lat_classes x lon_classes, lateral first, as the classes are numbered)."""
    params, probs = [], []
    for i in range(p_lat.shape[-1]):
        for j in range(p_lon.shape[-1]):
            lat = torch.full(p_lat.shape[:-1], i, dtype=torch.long, device=p_lat.device)
            params.append(decode(lat, torch.full_like(lat, j)))
            probs.append(p_lat[..., i] * p_lon[..., j])
    return torch.stack(params), torch.stack(probs)


def make_dof(kind: str, steps: int, per_vehicle_ok: bool = False) -> StudentDof | None:
    """The ``distribution`` option's degrees-of-freedom module (None for Gaussians); ``per_vehicle_ok``: the
    model predicts the per-vehicle offsets of ``student-t-vehicle`` (GSTCN)."""
    if kind not in DISTRIBUTIONS:
        raise ValueError(f"unknown distribution {kind!r}; use one of {', '.join(DISTRIBUTIONS)}")
    if kind == "student-t-vehicle":
        if not per_vehicle_ok:
            raise ConfigError("--distribution student-t-vehicle: degrees of freedom per vehicle are GSTCN's "
                              "(--model gstcn); this model takes gaussian, student-t or student-t-axes")
        return StudentDof(steps, per_vehicle=True)
    if kind == "student-t-axes":
        return StudentDof(steps, axes=2)
    return StudentDof(steps) if kind == "student-t" else None


def displacements(hist: torch.Tensor) -> torch.Tensor:
    """Per-step displacement (metres per history step); 0 at the first point and wherever history was back-filled."""
    # slicing rather than torch.diff: same values, and it exports to ONNX
    return hist - torch.cat([hist[:, :, :1], hist[:, :, :-1]], dim=2)


def to_params(out: torch.Tensor, hist: torch.Tensor, output: str = "cv_residual", pos_scale: float = 10.0):
    """Raw network outputs [B, N, F, 5] -> bivariate Gaussian parameters.

    Means are offsets (in units of ``pos_scale`` m) from each vehicle's last position (``output='offset'``)
    or from a constant-velocity extrapolation of its last 0.4 s (``'cv_residual'``); sigma = exp(.) clamped,
    rho = 0.999 tanh(.)."""
    F = out.shape[2]
    mu = hist[:, :, -1:, :] + out[..., :2] * pos_scale
    if output == "cv_residual":
        # velocity from the last 0.4 s (0 for a vehicle seen only at t0: its history is back-filled)
        v = (hist[:, :, -1:, :] - hist[:, :, -3:-2, :]) / 2.0
        steps = torch.arange(1, F + 1, dtype=hist.dtype, device=hist.device).view(1, 1, -1, 1)
        mu = mu + v * steps
    elif output != "offset":
        raise ValueError(f"unknown output {output!r}; use one of {', '.join(OUTPUTS)}")
    sigma = torch.exp(out[..., 2:4].clamp(-6.0, 6.0))
    rho = torch.tanh(out[..., 4:5]) * 0.999
    return torch.cat([mu, sigma, rho], dim=-1)


BASE_VELOCITIES = ("own", "own-or-neighbours")
TAIL_STEPS = 3  # history points per vehicle that the output layer reads (last position, velocity over 0.4 s)


def base_velocity(hist, hist_mask, veh_mask, min_distance: float = 1.0) -> torch.Tensor:
    """[B, N, 2] metres per history step: over the last 0.4 s where the vehicle was observed at t0 and 0.4 s
    before, else over the last 0.2 s where observed at t0 and 0.2 s before, else (its recent velocity
    unknown: seen at t0 only, or with the two points before t0 missing) the reciprocal-distance weighted
    mean at t0 of the velocities of the scene's vehicles that have one (0 if none has)."""
    h, m = hist, hist_mask & veh_mask.unsqueeze(-1)
    v4 = (h[:, :, -1] - h[:, :, -3]) / 2.0
    v2 = h[:, :, -1] - h[:, :, -2]
    has4 = m[:, :, -1] & m[:, :, -3]
    has2 = m[:, :, -1] & m[:, :, -2]
    own = torch.where(has4.unsqueeze(-1), v4, v2)
    has = has4 | has2  # [B, N]: the vehicle's own recent velocity is known
    known = has.to(h.dtype)
    d = h[:, :, -1].unsqueeze(2) - h[:, :, -1].unsqueeze(1)  # [B, N, N, 2]
    w = torch.rsqrt((d * d).sum(-1).clamp(min=min_distance * min_distance)) * known.unsqueeze(1)
    # a product and a sum rather than a matrix product: int8 quantization of the exported file (which
    # covers MatMul) would round these velocities
    total = (w.unsqueeze(-1) * (own * known.unsqueeze(-1)).unsqueeze(1)).sum(2)
    flow = total / w.sum(-1, keepdim=True).clamp(min=1e-12)
    return torch.where(has.unsqueeze(-1), own, flow)


def base_tail(hist, hist_mask, veh_mask, kind: str = "own", min_distance: float = 1.0) -> torch.Tensor:
    """[B, N, TAIL_STEPS, 2]: what ``to_params`` reads to place the means' constant-velocity base (the last
    point, and the velocity between the first and the last). ``kind='own'``: the last history points;
    ``'own-or-neighbours'``: three points on a line through the last position with :func:`base_velocity`
    (the same points as 'own' where t0 and 0.4 s before were observed). Shared by GSTCN and the baselines,
    so that the recipe's entering-vehicle fix is the same for all of them."""
    if kind == "own":
        return hist[:, :, -TAIL_STEPS:]
    if kind != "own-or-neighbours":
        raise ValueError(f"unknown base_velocity {kind!r}; use one of {', '.join(BASE_VELOCITIES)}")
    last = hist[:, :, -1]
    v = base_velocity(hist, hist_mask, veh_mask, min_distance)
    return torch.stack([last - 2 * v, last - v, last], 2)
