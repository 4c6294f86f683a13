"""Post-hoc calibration of a trained Student-t model: its degrees of freedom per future step refitted by
maximum likelihood on held-out scenes, its means and covariances (the network) unchanged.

Why: the degrees of freedom are learned with the network on the training scenes, and the recipe's training
scenes are mostly the per-vehicle NGSIM rows, whose neighbours are sparse and whose errors have heavier tails
than scenes with every neighbour (README, "Neighbours and the ellipses"). The tails' weight is one number
per step (``models.common.StudentDof``), so refitting it on scenes like those the model will be used on
changes nothing a deployed path computes but the shape of its ellipses, NLL and samples: every path reads
the dof from the model (``deploy.common.carry_dof``). The fit needs only the squared Mahalanobis distances
d2 of the true positions under the predicted covariances: with v dof the per-point NLL is, up to terms
free of v, log((v - 2) / v) + (v/2 + 1) log(1 + d2 / (v - 2)) (``gaussian.student_t_nll``).

``calibrate_checkpoint`` writes a new checkpoint (atomically, ``train.AtomicCheckpointIO``) with the refitted
dof and a record of what it was fitted on; with ``folds`` it also reports the coverage of the split's
scenes cross-fitted (each fold scored with the dof fitted on the others), an estimate of the gain on scenes
the fit did not see.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize_scalar

from .. import gaussian
from ..data.batching import scene_loader
from ..data.scenes import SceneDataset
from ..errors import ConfigError
from ..models.checkpoint import STATE_PREFIX, load_model, read_checkpoint
from ..models.common import PER_VEHICLE_UNSUPPORTED
from ..predict import check_spec
from .train import AtomicCheckpointIO

DOF_KEY = STATE_PREFIX + "student_dof.raw"
RAW_BOUNDS = (-3.0, 6.0)  # StudentDof's clamp of log(dof - 2): dof in 2.05 .. 405
LEVELS = (0.68, 0.95)
RESUME_ONLY = ("optimizer_states", "lr_schedulers", "loops", "callbacks", "current_model_state")


@torch.no_grad()
def squared_distances(model, ds: SceneDataset, idx, batch_size: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """d2 [vehicles, F] of the true positions under the predicted covariances (NaN where there is no truth)
    and the position in ``idx`` of each row's scene [vehicles]."""
    rows, scene = [], []
    start = 0
    for b in scene_loader(ds, idx, batch_size):
        d2 = gaussian.mahalanobis2(model(*b.inputs).double(), b.fut.double())
        d2 = torch.where(b.fut_mask, d2, torch.full_like(d2, float("nan")))
        keep = b.veh_mask.numpy()
        rows.append(d2.numpy()[keep])
        scene.append(np.broadcast_to(np.arange(start, start + len(b))[:, None], keep.shape)[keep])
        start += len(b)
    return np.concatenate(rows), np.concatenate(scene)


def dof_nll(v: float, d2: np.ndarray) -> float:
    """Mean NLL over the points d2 of the Student-t with v dof and the predicted covariance (terms free of v
    left out)."""
    return float(np.mean(np.log((v - 2) / v) + (v / 2 + 1) * np.log1p(d2 / (v - 2))))


def nll_points(d2: np.ndarray, dof: np.ndarray) -> float:
    """``dof_nll`` over every point of d2 [vehicles, F] with each step's dof (differences between two dof are
    differences of the full NLL: the terms left out are the same)."""
    cols = [c[~np.isnan(c)] for c in d2.T]
    return sum(dof_nll(v, c) * len(c) for v, c in zip(dof, cols)) / max(sum(len(c) for c in cols), 1)


def fit_dof(d2: np.ndarray) -> np.ndarray:
    """Per step, the dof (within StudentDof's bounds) that maximises the likelihood of the d2 [vehicles, F]."""
    out = []
    for col in d2.T:
        x = col[~np.isnan(col)]
        if len(x) == 0:
            raise ValueError("a future step without any true position to fit its degrees of freedom on")
        r = minimize_scalar(lambda a, x=x: dof_nll(2 + math.exp(a), x), bounds=RAW_BOUNDS, method="bounded",
                            options={"xatol": 1e-4})
        out.append(2 + math.exp(r.x))
    return np.array(out)


def inside(d2: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """[levels, vehicles, F]: is each point inside the t's ellipse of each level (``gaussian.ellipse_radius2``);
    a point without truth (NaN) is not."""
    r2 = np.stack([gaussian.ellipse_radius2(p, torch.as_tensor(dof)).numpy() for p in LEVELS])[:, None, :]
    return np.where(np.isnan(d2), np.inf, d2)[None] <= r2


def share(inside_: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """[levels, F] fraction of the points with truth that are inside."""
    return inside_.sum(1) / np.maximum((~np.isnan(d2)).sum(0), 1)


def coverage(d2: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """[levels, F] fraction of the points inside the t's ellipse of each level."""
    return share(inside(d2, dof), d2)


def largest_miss(cov: np.ndarray) -> float:
    """The largest |coverage - nominal| in points over the levels and steps."""
    return float(np.abs(cov - np.array(LEVELS)[:, None]).max() * 100)


def cross_fitted_coverage(d2: np.ndarray, scene: np.ndarray, folds: int) -> np.ndarray:
    """The coverage of every point with the dof fitted on the other folds' scenes (folds: contiguous blocks of
    the split's scenes, which come in time order, so that a fold shares few vehicle-moments with the rest)."""
    n = int(scene.max()) + 1
    if folds < 2 or folds > n:
        raise ConfigError(f"--folds {folds}: between 2 and the split's {n} scenes")
    fold = np.minimum(scene * folds // n, folds - 1)
    held_out = np.zeros((len(LEVELS),) + d2.shape, bool)
    for k in range(folds):
        held_out[:, fold == k] = inside(d2[fold == k], fit_dof(d2[fold != k]))
    return share(held_out, d2)


def calibrate_checkpoint(checkpoint, data, out, split: str = "val", folds: int = 0) -> dict:
    """Refit the dof of ``checkpoint`` (a Student-t model) on ``split`` of the prepared ``data`` and write
    the result to ``out``. Returns the record kept in the new checkpoint (``ck["calibration"]``): data,
    split, scenes, vehicles, the dof before and after, the split's coverage and NLL with each and, with
    ``folds``, its cross-fitted coverage."""
    checkpoint, out = Path(checkpoint), Path(out)
    ck = read_checkpoint(checkpoint)
    if DOF_KEY not in ck["state_dict"]:
        raise ConfigError(f"{checkpoint}: predicts Gaussians; calibrate refits a Student-t's degrees of freedom "
                          "(train with --distribution student-t, as --preset recipe does)")
    if ck["state_dict"][DOF_KEY].dim() != 1:
        raise ConfigError(f"{checkpoint}: predicts independent-axes t's (--distribution student-t-axes); calibrate "
                          "refits the bivariate Student-t's degrees of freedom only")
    if any(k.startswith(STATE_PREFIX + "dof_head.") for k in ck["state_dict"]):  # before the pass over the split
        raise ConfigError(f"{checkpoint}: {PER_VEHICLE_UNSUPPORTED}")
    if out.resolve() == checkpoint.resolve():
        raise ConfigError(f"{out}: the calibrated checkpoint must not replace the one it was made from")
    model = load_model(checkpoint)
    ds = SceneDataset.load(data)
    check_spec(model, ds)
    idx = ds.indices(split)
    if len(idx) == 0:
        raise ValueError(f"{data}: its {split} split is empty; calibrate fits on held-out scenes")
    d2, scene = squared_distances(model, ds, idx)
    before = gaussian.fixed_dof(model).numpy()
    after = fit_dof(d2)
    rec = {"data": str(data), "split": split, "scenes": int(len(idx)), "vehicles": int(len(d2)),
           "points": int((~np.isnan(d2)).sum()), "from": str(checkpoint),
           "dof_before": before.round(4).tolist(), "dof_after": after.round(4).tolist(),
           "levels": list(LEVELS)}
    for name, dof in (("before", before), ("after", after)):
        rec[f"coverage_{name}"] = coverage(d2, dof).round(4).tolist()
    rec["nll_gain"] = round(nll_points(d2, before) - nll_points(d2, after), 4)
    if folds:
        rec["folds"] = folds
        rec["coverage_cross_fitted"] = cross_fitted_coverage(d2, scene, folds).round(4).tolist()
    state = dict(ck["state_dict"])
    state[DOF_KEY] = torch.log(torch.as_tensor(after, dtype=state[DOF_KEY].dtype) - 2).clamp(*RAW_BOUNDS)
    # a model to use, not a run to resume: the optimizer, loop and callback states (EMA's raw weights among
    # them, which hold the old dof) are left out, so nothing can bring the old dof back
    ck = {k: v for k, v in ck.items() if k not in RESUME_ONLY}
    ck.update(state_dict=state, calibration=rec)
    AtomicCheckpointIO().save_checkpoint(ck, out)  # the project's one checkpoint writer (temporary + rename)
    return rec
