"""Predictions in the SOURCE coordinates and units of the input, from a file or from in-memory arrays."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from . import gaussian
from .data.batching import scene_loader
from .data.frame import from_model_frame, to_model_frame
from .data.scenes import SPLITS, SceneDataset
from .data.tracks import SourceTransform
from .errors import ConfigError, DataError
from .gaussian import covariance, draw, fixed_dof, per_vehicle_dof, predict_with_dof
from .spec import spec_of


def _dof_columns(dof, m: int, per_vehicle: bool = False) -> dict:
    """The Student-t columns of ``m`` vehicles' rows (every step's dof, repeated per vehicle; ``per_vehicle``:
    ``dof`` [m, F], each vehicle's own)."""
    if dof is None:
        return {}
    d = dof.numpy()
    if per_vehicle:
        return {"dof": d.ravel()}
    if d.ndim == 2:
        return {"dof_along": np.tile(d[:, 0], m), "dof_across": np.tile(d[:, 1], m)}
    return {"dof": np.tile(d, m)}


@torch.no_grad()
def predict_dataset(model, ds: SceneDataset, split: str | None = "test", batch_size: int = 128, samples: int = 0,
                    sampler: str = "trajectory", seed: int = 0) -> pd.DataFrame:
    """One row per scene / vehicle / future step: ids, frames, mean and covariance in source coordinates.

    For NGSIM sources the mean is the FRONT bumper (Local_X, Local_Y in feet; the per-vehicle files' local_x,
    local_y in metres), like the raw file; for CommonRoad the centre (x, y in metres). With ``samples`` K > 0
    a ``sample`` column is added: 0 on the rows of the means, 1..K on K sampled trajectories per vehicle
    (``gaussian.draw`` with ``sampler``, seeded by ``seed``; with the trajectory sampler a model with modes
    draws from its mixture, ``sampled_trajectories``; with ``sampler='point'`` from its ``forward``
    distribution), whose ``mu_*`` columns hold the sampled positions and whose covariances are empty.
    A Student-t predictor (``distribution='student-t'``) adds a ``dof`` column: the degrees of freedom of
    each step's t, whose mean and covariance are the row's (its samples are drawn from the t; with
    ``'student-t-vehicle'`` each vehicle's own); one with
    independent axes (``'student-t-axes'``) ``dof_along`` and ``dof_across`` instead: those of the t of the
    error along the model frame's first axis (along the lanes in the road frame) and of the t of the error
    across given it (``gaussian.py``). That family is defined by the model frame's Cholesky factor and, unlike
    the Gaussian and the bivariate t, does not survive the map to source coordinates: the rows give its mean
    and covariance there, the shape of its tails only in the model frame."""
    model.eval()
    check_spec(model, ds)
    if samples < 0:
        raise ConfigError(f"--samples must be >= 0, got {samples}")
    idx = ds.indices(split)
    step = ds.config.step
    gen = torch.Generator().manual_seed(seed)
    per_vehicle = per_vehicle_dof(model)
    parts = []
    for b in scene_loader(ds, idx, batch_size):
        pt, dof = predict_with_dof(model, *b.inputs)
        pt = pt.double()
        dof = None if dof is None else dof.detach().double().cpu()
        p = pt.numpy()
        draws = sampled_trajectories(model, b.inputs, pt, samples, gen, sampler, dof).numpy() if samples else None
        bi, ni = np.nonzero(b.veh_mask.numpy())
        if per_vehicle:
            dof = dof[bi, ni]  # [M, F], the rows' vehicles
        track = b.track.numpy()[bi, ni]
        prm = p[bi, ni]  # [M, F, 5]
        origin = b.origin.numpy()[bi]
        scene = b.scene.numpy()[bi]
        t0 = ds.sc_t0[scene]
        rec = ds.trk_rec[track]
        F = prm.shape[1]
        steps = np.arange(1, F + 1)
        for r in np.unique(rec):
            sel = rec == r
            name = ds.recordings[r]
            tf = ds.transforms[name]
            lengths = ds.trk_length[track[sel]]
            mu_src, cov_src = from_model_frame(prm[sel], origin[sel], tf, lengths)
            m = int(sel.sum())
            ids = {
                "scene": np.repeat(scene[sel], F), "recording": name,
                "vehicle_id": np.repeat(ds.trk_vid[track[sel]], F),
                "is_centre": np.repeat(ni[sel] == ds.sc_centre[scene[sel]], F),
                "t0_frame": np.repeat(t0[sel], F), "step": np.tile(steps, m),
                "frame": (t0[sel][:, None] + steps[None, :] * step).ravel(),
            }
            parts.append(pd.DataFrame(ids | ({"sample": 0} if samples else {}) | {
                f"mu_{tf.axes[0]}": mu_src[..., 0].ravel(), f"mu_{tf.axes[1]}": mu_src[..., 1].ravel(),
                f"cov_{tf.axes[0]}{tf.axes[0]}": cov_src[..., 0, 0].ravel(),
                f"cov_{tf.axes[0]}{tf.axes[1]}": cov_src[..., 0, 1].ravel(),
                f"cov_{tf.axes[1]}{tf.axes[1]}": cov_src[..., 1, 1].ravel(), "units": tf.units,
            } | _dof_columns(dof[sel] if per_vehicle else dof, m, per_vehicle)))
            for k in range(samples):
                # a sampled trajectory is a set of positions: mapped like means (its covariance is not used)
                sp = prm[sel].copy()
                sp[..., :2] = draws[k][bi, ni][sel]
                s_src, _ = from_model_frame(sp, origin[sel], tf, lengths)
                parts.append(pd.DataFrame(ids | {"sample": k + 1, f"mu_{tf.axes[0]}": s_src[..., 0].ravel(),
                                                 f"mu_{tf.axes[1]}": s_src[..., 1].ravel(), "units": tf.units}))
    if not parts:
        raise DataError(f"no scenes in split {split!r}")
    df = pd.concat(parts, ignore_index=True)
    if samples:  # each vehicle's mean, then its samples
        df = df.sort_values(["scene", "vehicle_id", "sample", "step"], kind="stable", ignore_index=True)
    return df


def sampled_trajectories(model, inputs, params: torch.Tensor, k: int, generator: torch.Generator,
                         sampler: str = "trajectory", dof: torch.Tensor | None = None) -> torch.Tensor:
    """k sampled trajectories [k, B, N, F, 2] of the predictions ``params`` = ``model(*inputs)``: from the
    model's mixture where it has modes (``evaluation.mixture.modes_of``: a model with maneuvers, whose
    ``forward`` is the most probable one only; an ensemble's members) and whole trajectories are asked for,
    else ``gaussian.draw`` from ``params`` (with ``dof``, the prediction's own of a per-vehicle model, else
    the model's)."""
    from .evaluation.mixture import modes_of

    modes = modes_of(model) if sampler == "trajectory" else None
    if modes is not None:
        return modes(*inputs).sample_trajectories(k, generator)
    return draw(params, k, generator, sampler, dof if per_vehicle_dof(model) else fixed_dof(model))


def check_spec(model, ds: SceneDataset, data=None) -> None:
    """A model reads exactly the history its spec names and writes its future: refuse other scenes (``data``:
    the dataset's file, to name in the message)."""
    ms, dsp = spec_of(model), ds.spec
    data = data if data is not None else getattr(ds, "path", None)
    where = f"{data}: " if data is not None else ""
    if (ms.hz, ms.hist_steps, ms.fut_steps) != (dsp.hz, dsp.hist_steps, dsp.fut_steps):
        raise DataError(f"{where}the model was trained on scenes of {ms.hist_steps} history / {ms.fut_steps} future "
                         f"points at {ms.hz:g} Hz, this dataset has {dsp.hist_steps} / {dsp.fut_steps} at "
                         f"{dsp.hz:g} Hz; prepare the data with the model's --history / --future")
    if ms.order != dsp.order:
        raise DataError(f"{where}the model was trained on scenes with their vehicles in {ms.order!r} order, this "
                         f"dataset has them in {dsp.order!r} order (GSTCN reads neighbouring vehicle indices); "
                         f"prepare the data with --order {ms.order}")
    other = [f"{k} {getattr(ms, k):g} -> {getattr(dsp, k):g}" for k in ("lon_range", "adjacent_lanes", "lateral_range")
             if getattr(ms, k) != getattr(dsp, k)]
    if other:  # the model runs, on neighbourhoods other than those it learned from: said, not refused
        print(f"warning: {where}scenes cut with other neighbourhoods than the model was trained on ("
              f"{', '.join(other)}: the model's, then the data's; gstcn prepare --range / --adjacent-lanes)",
              file=sys.stderr)


PREDICTION_FORMATS = (".csv", ".parquet")


def check_predictions_path(out: str | Path) -> Path:
    """The file ``write_predictions`` will write, refused before any work where it names no format."""
    out = Path(out)
    if out.suffix.lower() not in PREDICTION_FORMATS:
        raise ConfigError(f"{out}: use a .csv or .parquet file name")
    return out


def write_predictions(df: pd.DataFrame, out: str | Path) -> Path:
    out = check_predictions_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    if out.suffix.lower() == ".parquet":
        df.to_parquet(tmp, index=False)
    else:
        df.to_csv(tmp, index=False)
    tmp.replace(out)
    return out


MAX_COORD = 1e7  # |coordinate| of any input point, in the caller's units; beyond it float32 inputs lose metres


@torch.no_grad()
def predict_arrays(model, history: np.ndarray, mask: np.ndarray | None = None,
                   transform: SourceTransform | None = None, lengths: np.ndarray | None = None,
                   centre: int = 0, return_dof: bool = False) -> tuple[np.ndarray, ...]:
    """Predict one scene given in memory.

    history [N, T, 2]: past positions at the model's rate (``spec_of(model)``: T = hist_steps), the last
    point at t0 (NaN or ``mask`` False where missing; every vehicle must be observed at t0). With
    ``transform`` the positions are in the source's coordinates (e.g. NGSIM feet, front bumper, with
    ``lengths`` in metres) and so are the results; otherwise road frame metres. The vehicles should be in
    the canonical order the model was trained in (``spec_of(model).order``, ``data.scenes.canonical_order``).
    Returns mean [N, F, 2] and covariance [N, F, 2, 2]; with ``return_dof`` also the Student-t's degrees of
    freedom each point is read with, [N, F] (a per-step t's dof for every vehicle, a per-vehicle t's own;
    [N, F, 2] along / across for the independent-axes t), or None for a Gaussian predictor: the mean and
    covariance alone do not say how heavy a t's tails are.
    """
    h = np.asarray(history, float)
    spec = spec_of(model)
    if h.ndim != 3 or h.shape[-1] != 2:
        raise DataError(f"history must be [N, T, 2], got {h.shape}")
    if h.shape[1] != spec.hist_steps:
        raise DataError(f"history has {h.shape[1]} points; the model reads {spec.hist_steps} "
                         f"({spec.hist_seconds:g} s at {spec.hz:g} Hz, the last at t0)")
    if len(h) == 0:
        raise DataError("history holds no vehicle: give at least one [N >= 1, T, 2]")
    if np.isinf(h).any():
        v, k = np.argwhere(np.isinf(h).any(-1))[0]
        raise DataError(f"history of vehicle {v} at point {k} is infinite; mark missing points NaN (or in mask)")
    if np.nanmax(np.abs(h), initial=0.0) > MAX_COORD:
        v, k = np.argwhere(np.abs(h) > MAX_COORD)[0][:2]
        raise DataError(f"history of vehicle {v} at point {k} is beyond {MAX_COORD:g} (a corrupt coordinate)")
    if mask is not None and np.shape(mask) != h.shape[:2]:
        raise DataError(f"mask must be [N, T] = {h.shape[:2]}, got {np.shape(mask)}")
    if not (isinstance(centre, (int, np.integer)) and 0 <= centre < len(h)):
        raise DataError(f"centre must be a vehicle index in 0..{len(h) - 1}, got {centre!r}")
    m = ~np.isnan(h).any(-1) if mask is None else np.asarray(mask, bool) & ~np.isnan(h).any(-1)
    if not m[:, -1].all():
        raise DataError(f"every vehicle must be observed at the last history point (t0); vehicle "
                         f"{int(np.flatnonzero(~m[:, -1])[0])} is not")
    if lengths is None:
        lengths = np.zeros(len(h))
    else:
        try:
            lengths = np.broadcast_to(np.asarray(lengths, float), (len(h),)).copy()  # one per vehicle, or one
        except (TypeError, ValueError):
            raise DataError(f"lengths must be one number per vehicle ({len(h)}) or one for all, got "
                            f"{np.shape(lengths)}") from None
        bad = ~(np.isfinite(lengths) & (lengths >= 0))
        if bad.any():  # a NaN length made its history 0 while its mask stayed on, moving the others
            raise DataError(f"lengths must be finite and >= 0 metres; vehicle {int(np.flatnonzero(bad)[0])}'s "
                            f"is {lengths[bad][0]}")
    rel, origin = to_model_frame(h[None], m[None], np.array([centre]), transform, lengths[None])
    p, dof = gaussian.predict_with_dof(model, torch.tensor(rel, dtype=torch.float32), torch.tensor(m[None]),
                                       torch.ones(1, len(h), dtype=torch.bool))
    mean, cov = from_model_frame(p[0].double().numpy(), origin[0], transform, lengths)
    if not return_dof:
        return mean, cov
    if dof is None:
        return mean, cov, None
    d = dof.detach().double().cpu().numpy()
    d = d[0] if d.ndim == 3 else np.broadcast_to(d, (len(h),) + d.shape).copy()  # per vehicle, or per step
    return mean, cov, d


__all__ = ["SPLITS", "covariance", "predict_arrays", "predict_dataset", "write_predictions"]
