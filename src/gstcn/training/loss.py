"""The loss a predictor is trained with: the NLL of its predictive distribution (``gaussian.py``: the
bivariate Gaussian, or the Student-t of a model with ``distribution='student-t'``) over valid vehicle-steps,
or the model's own ``training_loss`` where it predicts maneuvers."""
from __future__ import annotations

import torch

from ..data.batching import SceneBatch
from ..gaussian import masked_nll, predict_with_dof
from ..models.common import has_maneuvers


def training_loss(model, batch: SceneBatch) -> torch.Tensor:
    """The loss of ``model`` on a batch from ``collate_scenes``: its own ``training_loss`` where it predicts
    maneuvers (CS-LSTM-M, GSTCN-M: NLL under the true maneuvers + their cross-entropy), the masked NLL
    otherwise."""
    if has_maneuvers(model):
        return model.training_loss(batch)
    params, dof = predict_with_dof(model, batch.hist, batch.hist_mask, batch.veh_mask)
    return masked_nll(params, batch.fut, batch.fut_mask, dof)
