"""Test-time mirroring, measured and not kept: a checkpoint's predictions on the test split as they are,
on the scenes mirrored across the road (lateral positions negated, the vehicles put back in the canonical
order for the mirrored lanes as training's --mirror does - the TDE convolves across neighbouring vehicle
slots, so GSTCN depends on that order - and the predicted mu_y and rho negated back), and the equal-weight
mixture of the two (moment-matched, as ``--ensemble``), scored like ``gstcn evaluate`` (the CVs' rows
left out).

    python scripts/mirror_average.py runs/us101-lf.npz runs/x-d0/checkpoints/best.ckpt [more checkpoints]

With several checkpoints each column is their ensemble."""
import sys

import torch
from torch import nn

from gstcn import gaussian
from gstcn.data.scenes import SceneDataset
from gstcn.evaluation.evaluate import evaluate_all, format_calibration, format_table
from gstcn.models.checkpoint import load_model
from gstcn.models.ensemble import Ensemble
from gstcn.spec import spec_of
from gstcn.training.train import LANE_WIDTH


class Mirrored(nn.Module):
    """A predictor applied to the scene mirrored across the road, its Gaussians mirrored back; a Student-t
    model's degrees of freedom carried as they are (the mirror changes neither axis's tails), so that it is
    scored as its t rather than as the Gaussian of the same covariance."""

    def __init__(self, model):
        super().__init__()
        self.model, self.spec, self.arch = model, spec_of(model), getattr(model, "arch", "gstcn")

    def forward(self, hist, hist_mask, veh_mask):
        h = hist.clone()
        h[..., 1] = -h[..., 1]
        # canonical order of the mirrored scene (training's _reorder_mirrored): lane at t0, front to back
        pos = h[:, :, -1]
        key = torch.round(pos[..., 1] / LANE_WIDTH) * 1e5 - pos[..., 0].clamp(-4e4, 4e4)
        key = torch.where(veh_mask, key, torch.full_like(key, float("inf")))
        perm = torch.argsort(key, dim=1, stable=True)
        take = lambda t: t.gather(1, perm.view(*perm.shape, *([1] * (t.dim() - 2))).expand_as(t))
        p = self.model(take(h), take(hist_mask), take(veh_mask))
        p = p.gather(1, torch.argsort(perm, 1).view(*perm.shape, 1, 1).expand_as(p)).clone()  # back to the order given
        p[..., 1] = -p[..., 1]  # mu_y
        p[..., 4] = -p[..., 4]  # rho
        return p

    def dof(self):
        return gaussian.dof_of(self.model)  # a per-vehicle model's raises, naming its option


def predictors(models) -> dict:
    return {"as is": Ensemble(models).eval(), "mirrored": Ensemble([Mirrored(m) for m in models]).eval(),
            "both averaged": Ensemble(models + [Mirrored(m) for m in models]).eval()}


def main(argv) -> int:
    data, checkpoints = argv[0], argv[1:]
    ds = SceneDataset.load(data)
    rep = evaluate_all(predictors([load_model(c).eval() for c in checkpoints]), ds, "test", 5, 0)
    print("\n".join(line for line in format_table(rep).splitlines() if "CV" not in line))
    print("\n".join(line for line in format_calibration(rep).splitlines() if "CV" not in line))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
