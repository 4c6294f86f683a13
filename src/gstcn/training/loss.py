"""The loss a predictor is trained with: the NLL of its predictive distribution (``gaussian.py``: the
bivariate Gaussian, or the Student-t of a model with ``distribution='student-t'``) over valid vehicle-steps,
or the model's own ``training_loss`` where it has one."""
from __future__ import annotations

import torch

from ..data.batching import SceneBatch
from ..gaussian import dof_of, masked_nll


def training_loss(model, batch: SceneBatch) -> torch.Tensor:
    """The loss of ``model`` on a batch from ``collate_scenes``: its own ``training_loss`` where it has one
    (CS-LSTM-M: NLL under the true maneuvers + their cross-entropy), the masked NLL otherwise."""
    if hasattr(model, "training_loss"):
        return model.training_loss(batch)
    return masked_nll(model(batch.hist, batch.hist_mask, batch.veh_mask), batch.fut, batch.fut_mask, dof_of(model))
