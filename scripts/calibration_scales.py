"""Can a per-horizon scale of the predicted covariances, fitted on a large validation split, bring the
68% / 95% ellipses to nominal on unseen test sets? Prints the scales fitted two ways (the NLL's closed form
s^2 = mean squared Mahalanobis distance / 2, and the scale that minimises the larger of the two coverage
misses on validation) and the 68% / 95% coverage at 1..5 s on each test set before and after. Then a
post-hoc Student-t per step: scale s and degrees of freedom v fitted by maximum likelihood to the squared
Mahalanobis distances (the t of shape s^2 Sigma, v), on validation (applied to every set: the coverage of
its ellipses) and, as a diagnostic of how heavy each set's tails are, on each set itself (its v only).

    python scripts/calibration_scales.py CHECKPOINT [--data runs/us101-lf.npz] [--extra runs/partial.npz]
        [--test runs/us101-lf.npz runs/cross-mona.npz]

Validation = the --extra-val split: --data's val scenes and the extra dataset's unseen val blocks."""
import argparse

import numpy as np
import torch
from scipy.optimize import minimize
from scipy.special import gammaln

from gstcn import gaussian
from gstcn.data.batching import scene_loader
from gstcn.data.scenes import SceneDataset
from gstcn.models.checkpoint import load_model
from gstcn.training.train import with_extra_data

LEVELS = (0.68, 0.95)


@torch.no_grad()
def mahalanobis2(model, ds, idx) -> np.ndarray:
    """[vehicles, F] squared Mahalanobis distances of the true positions, NaN where there is no truth."""
    out = []
    for b in scene_loader(ds, idx, 128):
        d2 = gaussian.mahalanobis2(model(*b.inputs).double(), b.fut.double())
        out.append(np.where(b.fut_mask.numpy(), d2.numpy(), np.nan).reshape(-1, d2.shape[-1]))
    return np.concatenate(out)


def coverage(d2: np.ndarray, s: np.ndarray) -> np.ndarray:
    """[levels, F] fraction inside each ellipse with the covariances scaled by s^2 per step."""
    r2 = np.array([gaussian.ellipse_radius2(p) for p in LEVELS])[:, None, None]
    ok = ~np.isnan(d2)
    inside = (np.where(ok, d2, np.inf) / s**2)[None] <= r2
    return inside.sum(1) / ok.sum(0)


def t_fit(d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step: scale s and dof v of the 2-D Student-t with shape s^2 Sigma that maximise the likelihood
    of the squared Mahalanobis distances d2 [vehicles, F] (their density's terms that depend on s, v)."""
    def nll(q, x):
        s2, v = np.exp(2 * q[0]), np.exp(q[1])
        return -np.mean(gammaln(v / 2 + 1) - gammaln(v / 2) - np.log(v * s2) - (v / 2 + 1) * np.log1p(x / (s2 * v)))
    fits = [minimize(nll, [0.0, np.log(5.0)], args=(x[~np.isnan(x)],), method="Nelder-Mead").x for x in d2.T]
    return np.exp([f[0] for f in fits]), np.exp([f[1] for f in fits])


def t_coverage(d2: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[levels, F] fraction inside the t's ellipses (shape s^2 Sigma, dof v): d2 / s^2 <= v ((1-p)^(-2/v) - 1)."""
    ok = ~np.isnan(d2)
    r2 = np.stack([v * ((1 - p) ** (-2 / v) - 1) for p in LEVELS])[:, None, :]
    inside = (np.where(ok, d2, np.inf) / s**2)[None] <= r2
    return inside.sum(1) / ok.sum(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", default="runs/us101-lf.npz")
    ap.add_argument("--extra", default="runs/partial.npz")
    ap.add_argument("--test", nargs="+", default=["runs/us101-lf.npz", "runs/cross-mona.npz"])
    a = ap.parse_args()
    model = load_model(a.checkpoint).eval()
    if gaussian.dof_of(model) is not None:
        raise SystemExit(f"{a.checkpoint}: a Student-t model; this script rescales Gaussians (its coverage is the "
                         "Gaussian's): use scripts/extra_val_metrics.py or gstcn evaluate")
    joined, _ = with_extra_data(SceneDataset.load(a.data), [a.extra], extra_val=True)
    val = mahalanobis2(model, joined, joined.indices("val"))
    steps = val.shape[1]
    s_nll = np.sqrt(np.nanmean(val, 0) / 2)
    grid = np.exp(np.linspace(np.log(0.5), np.log(2.0), 301))
    miss = np.stack([np.abs(coverage(val, np.full(steps, g)) - np.array(LEVELS)[:, None]).max(0) for g in grid])
    s_cov = grid[miss.argmin(0)]
    h = np.arange(4, steps, 5)  # 1..5 s at 5 Hz
    print(f"validation: {len(joined.indices('val'))} scenes, {int((~np.isnan(val)).any(1).sum())} vehicles")
    print("scale (NLL)     ", np.round(s_nll[h], 3).tolist())
    print("scale (coverage)", np.round(s_cov[h], 3).tolist())
    sets = [("validation", val)] + [(p, mahalanobis2(model, ds, ds.indices("test")))
                                    for p in a.test for ds in [SceneDataset.load(p)]]
    for name, d2 in sets:
        for how, s in (("as predicted", np.ones(steps)), ("NLL scale", s_nll), ("coverage scale", s_cov)):
            c = np.round(100 * coverage(d2, s)[:, h], 1)
            print(f"{name}, {how}: 68% {c[0].tolist()}  95% {c[1].tolist()}")
    t_s, t_v = t_fit(val)
    print("post-hoc t fitted on validation: scale", np.round(t_s[h], 3).tolist(), "dof", np.round(t_v[h], 2).tolist())
    for name, d2 in sets:
        c = np.round(100 * t_coverage(d2, t_s, t_v)[:, h], 1)
        own = np.round(t_fit(d2)[1][h], 2).tolist()
        print(f"{name}, validation's t: 68% {c[0].tolist()}  95% {c[1].tolist()}; dof fitted on this set: {own}")


if __name__ == "__main__":
    main()
