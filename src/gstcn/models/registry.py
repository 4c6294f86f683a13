"""Names of the learned predictors, so training, checkpoints, experiments and benchmarks build them alike."""
from __future__ import annotations

from torch import nn

from .baselines import CSLSTM, VLSTM, CSLSTMConfig, VLSTMConfig
from .gstcn import GSTCN, GSTCNConfig

ARCHS = {
    "gstcn": (GSTCN, GSTCNConfig, {}),
    "vlstm": (VLSTM, VLSTMConfig, {}),
    "cslstm": (CSLSTM, CSLSTMConfig, {}),
    "cslstm-m": (CSLSTM, CSLSTMConfig, {"use_maneuvers": True}),
}
DISPLAY = {"gstcn": "GSTCN", "vlstm": "V-LSTM", "cslstm": "CS-LSTM", "cslstm-m": "CS-LSTM-M", "cv": "CV (Kalman)"}


def make_config(arch: str, **overrides):
    if arch not in ARCHS:
        raise ValueError(f"unknown model {arch!r}; choose from {', '.join(ARCHS)}")
    _, cfg_cls, fixed = ARCHS[arch]
    return cfg_cls(**{**fixed, **overrides})


def build_model(arch: str, cfg=None) -> nn.Module:
    """arch name + config (dataclass, dict or None for the defaults) -> untrained module."""
    if arch not in ARCHS:
        raise ValueError(f"unknown model {arch!r}; choose from {', '.join(ARCHS)}")
    cls, cfg_cls, fixed = ARCHS[arch]
    if cfg is None:
        cfg = make_config(arch)
    elif isinstance(cfg, dict):
        cfg = cfg_cls(**cfg)
    model = cls(cfg)
    model.arch = arch  # the registry name travels with the model (tables, checkpoints name it from here)
    return model
