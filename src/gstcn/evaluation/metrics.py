"""The one place where errors are computed; every command, experiment and benchmark uses these.

RMSE_t = sqrt( sum over valid vehicles n of ||mu_t^n - y_t^n||^2 / number of valid vehicles at t )
(the paper's formula, pooled over all test scenes), reported at 1..5 s = future points 5, 10, ..., 25 at
5 Hz, and their average. ADE: mean Euclidean error over all valid future points; FDE: Euclidean error at
the last future point, over vehicles observed there. Best-of-K: K trajectories are sampled from the
predicted Gaussians (each point from its own bivariate normal), and for every vehicle the one sample with
the lowest ADE over its valid points is kept, the same sample at every horizon.
"""
from __future__ import annotations

import numpy as np
import torch

from ..training.loss import bivariate_nll


class MetricAccumulator:
    """Accumulate squared errors per horizon over batches; all vehicles and the centre vehicle."""

    def __init__(self, fut_steps: int, hz: int = 5):
        self.hz = hz
        self.horizons = [s for s in range(hz, fut_steps + 1, hz)]
        self.se = np.zeros(fut_steps)
        self.n = np.zeros(fut_steps)
        self.se_c = np.zeros(fut_steps)
        self.n_c = np.zeros(fut_steps)
        self.ade_sum = self.ade_n = 0.0
        self.fde_sum = self.fde_n = 0.0
        self.nll_sum = self.nll_n = 0.0
        self.scenes = 0

    def update(self, mu: torch.Tensor, fut: torch.Tensor, mask: torch.Tensor, centre: torch.Tensor,
               params: torch.Tensor | None = None) -> None:
        """mu [B, N, F, 2], fut [B, N, F, 2], mask [B, N, F] (valid future points), centre [B]."""
        err2 = ((mu.double() - fut.double()) ** 2).sum(-1)
        m = mask.double()
        self.se += (err2 * m).sum((0, 1)).cpu().numpy()
        self.n += m.sum((0, 1)).cpu().numpy()
        b = torch.arange(mu.shape[0])
        ec, mc = err2[b, centre], m[b, centre]
        self.se_c += (ec * mc).sum(0).cpu().numpy()
        self.n_c += mc.sum(0).cpu().numpy()
        e = err2.sqrt()
        self.ade_sum += float((e * m).sum())
        self.ade_n += float(m.sum())
        self.fde_sum += float((e[..., -1] * m[..., -1]).sum())
        self.fde_n += float(m[..., -1].sum())
        if params is not None:
            nll = bivariate_nll(params.double(), fut.double())
            self.nll_sum += float((nll * m).sum())
            self.nll_n += float(m.sum())
        self.scenes += mu.shape[0]

    def result(self) -> dict:
        def rmse(se, n):
            return [float(np.sqrt(se[s - 1] / n[s - 1])) if n[s - 1] > 0 else float("nan") for s in self.horizons]
        r_all, r_c = rmse(self.se, self.n), rmse(self.se_c, self.n_c)
        return {
            "rmse": r_all, "rmse_avg": float(np.mean(r_all)),
            "rmse_centre": r_c, "rmse_centre_avg": float(np.mean(r_c)),
            "ade": self.ade_sum / max(self.ade_n, 1), "fde": self.fde_sum / max(self.fde_n, 1),
            "nll": self.nll_sum / self.nll_n if self.nll_n else float("nan"),
            "horizons_s": [s / self.hz for s in self.horizons],
            "scenes": self.scenes, "vehicle_points_at_5s": int(self.n[self.horizons[-1] - 1]) if self.horizons else 0,
            "centre_points_at_5s": int(self.n_c[self.horizons[-1] - 1]) if self.horizons else 0,
        }


def sample_trajectories(params: torch.Tensor, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """k samples per point from the bivariate normals: params [..., 5] -> [k, ..., 2]."""
    mu, sx, sy, rho = params[..., :2], params[..., 2], params[..., 3], params[..., 4]
    z = torch.randn((k,) + params.shape[:-1] + (2,), generator=generator, dtype=params.dtype, device=params.device)
    x = mu[..., 0] + sx * z[..., 0]
    y = mu[..., 1] + sy * (rho * z[..., 0] + torch.sqrt((1 - rho * rho).clamp(min=0)) * z[..., 1])
    return torch.stack([x, y], dim=-1)


def best_of_k(params: torch.Tensor, fut: torch.Tensor, mask: torch.Tensor, k: int = 5,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """The per-vehicle best of k sampled trajectories (lowest ADE over valid points): [B, N, F, 2]."""
    s = sample_trajectories(params, k, generator)  # [k, B, N, F, 2]
    e = ((s - fut.unsqueeze(0)) ** 2).sum(-1).sqrt()
    m = mask.unsqueeze(0).to(e.dtype)
    ade = (e * m).sum(-1) / m.sum(-1).clamp(min=1)  # [k, B, N]
    best = ade.argmin(0)  # [B, N]
    idx = best[None, :, :, None, None].expand(1, *s.shape[1:])
    return s.gather(0, idx)[0]
