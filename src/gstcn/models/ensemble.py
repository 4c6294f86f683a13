"""Several trained predictors of one scene spec as one predictor (seeds of one recipe, or different models).

Each point's prediction is the equal-weight mixture of the members' bivariate Gaussians, moment-matched to
one Gaussian: mean = average of the means; covariance = average of (covariance + mean offset outer
product), so the members' disagreement widens the ellipse. Where every member predicts Student-t steps
(``distribution='student-t'``) the ensemble does too, with that mean and covariance and the members'
average degrees of freedom per step (``dof``): an approximation, as is the moment-matched Gaussian (a
mixture of t's is no t), which keeps the members' tails. Same interface as every predictor; evaluation
and predict take it like a single model (``gstcn evaluate --checkpoint A B C --ensemble``).
"""
from __future__ import annotations

import torch
from torch import nn

from .. import gaussian
from ..spec import spec_of


class Ensemble(nn.Module):
    def __init__(self, members):
        super().__init__()
        members = list(members)
        if not members:
            raise ValueError("an ensemble needs at least one member")
        specs = {spec_of(m) for m in members}
        if len(specs) > 1:
            raise ValueError(f"ensemble members were trained for different scene specs: {sorted(map(str, specs))}")
        self.members = nn.ModuleList(members)
        self.spec = specs.pop()
        archs = sorted({getattr(m, "arch", "gstcn") for m in members})
        self.arch = archs[0] if len(archs) == 1 else "+".join(archs)

    def forward(self, hist: torch.Tensor, hist_mask: torch.Tensor, veh_mask: torch.Tensor) -> torch.Tensor:
        ps = torch.stack([m(hist, hist_mask, veh_mask) for m in self.members])  # [K, B, N, F, 5]
        return mixture_to_gaussian(ps)

    def dof(self) -> torch.Tensor | None:
        """The members' average degrees of freedom per step where all are Student-t models, else None."""
        dofs = [gaussian.fixed_dof(m) for m in self.members]
        if any(d is None for d in dofs):
            return None
        if len({tuple(d.shape) for d in dofs}) > 1:
            raise ValueError("an ensemble's members mix the bivariate Student-t and the independent-axes one "
                             "(--distribution student-t and student-t-axes); use members of one distribution")
        return torch.stack(dofs).mean(0)


def mixture_to_gaussian(ps: torch.Tensor) -> torch.Tensor:
    """[K, ..., 5] equal-weight mixture components -> [..., 5] the moment-matched Gaussian."""
    mu = ps[..., :2].mean(0)
    d = ps[..., :2] - mu
    second = (gaussian.covariance(ps) + d.unsqueeze(-1) * d.unsqueeze(-2)).mean(0)
    sx = second[..., 0, 0].clamp(min=0).sqrt()
    sy = second[..., 1, 1].clamp(min=0).sqrt()
    rho = (second[..., 0, 1] / (sx * sy).clamp(min=1e-12)).clamp(-0.999, 0.999)
    return torch.cat([mu, sx.unsqueeze(-1), sy.unsqueeze(-1), rho.unsqueeze(-1)], -1)
