"""Every predictor by name: training, checkpoints, evaluation, experiments, bench and the CLI build them here.

Adding a model: write its module and config dataclass (fields made with ``common.option`` become its
command-line flags, fields made with ``common.spec_field`` are filled from the data's scene spec), then add
one :class:`Entry` to ``REGISTRY``. Nothing else keeps a list of models.
"""
from __future__ import annotations

import argparse
from dataclasses import MISSING, dataclass, field, fields, replace

from torch import nn

from ..spec import SceneSpec, spec_of
from .baselines import CSLSTM, VLSTM, CSLSTMConfig, VLSTMConfig
from .cv import ConstantVelocityKF, CVConfig, LastTwoPointsCV
from .gstcn import GSTCN, GSTCNConfig


@dataclass(frozen=True)
class Entry:
    name: str
    display: str  # how tables name it
    model: type
    config: type
    fixed: dict = field(default_factory=dict)  # config values that define this entry (CS-LSTM-M: maneuvers)
    trained: bool = True  # False: usable as it is (CV)
    baseline: bool = True  # compared against GSTCN in the paper's tables
    about: str = ""


REGISTRY: dict[str, Entry] = {e.name: e for e in [
    Entry("gstcn", "GSTCN", GSTCN, GSTCNConfig, baseline=False, about="GSTCN (the paper's model)"),
    Entry("vlstm", "V-LSTM", VLSTM, VLSTMConfig, about="LSTM encoder-decoder on the vehicle's own past"),
    Entry("cslstm", "CS-LSTM", CSLSTM, CSLSTMConfig, about="convolutional social pooling LSTM"),
    Entry("cslstm-m", "CS-LSTM-M", CSLSTM, CSLSTMConfig, {"use_maneuvers": True},
          about="CS-LSTM with maneuver classes"),
    Entry("cv", "CV (Kalman)", ConstantVelocityKF, CVConfig, trained=False,
          about="constant-velocity Kalman filter (not trained)"),
    Entry("cv2", "CV (last 2 points)", LastTwoPointsCV, CVConfig, trained=False,
          about="constant velocity of the last two history points, the filter's covariance (not trained)"),
]}


def entry(name: str) -> Entry:
    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r}; choose from {', '.join(REGISTRY)}")
    return REGISTRY[name]


def names(trained: bool | None = None, baseline: bool | None = None) -> list[str]:
    """Registered names, optionally only the trained (or untrained) ones, only the baselines (or not)."""
    return [e.name for e in REGISTRY.values()
            if (trained is None or e.trained == trained) and (baseline is None or e.baseline == baseline)]


def display(name: str) -> str:
    return entry(name).display


def label(arch: str) -> str:
    """A model's name in a report: its registry display name, or ``arch`` itself where it is not registered."""
    return display(arch) if arch in REGISTRY else arch


def make_config(arch: str, spec: SceneSpec | None = None, **overrides):
    """The config of ``arch`` with its defaults, ``overrides`` and (where given) the scene spec's fields."""
    e = entry(arch)
    cfg = e.config(**{**e.fixed, **overrides})
    return with_spec(cfg, spec) if spec is not None else cfg


def with_spec(cfg, spec: SceneSpec):
    """``cfg`` with every field that comes from the scene spec (``spec_field``) set from ``spec``."""
    return replace(cfg, **{f.name: getattr(spec, f.metadata["spec"]) for f in fields(cfg) if "spec" in f.metadata})


def build_model(arch: str, cfg=None, spec: SceneSpec | None = None) -> nn.Module:
    """arch name + config (dataclass, dict or None for the defaults) [+ scene spec] -> untrained module.

    The module carries its registry name (``.arch``) and scene spec (``.spec``), which checkpoints and
    exported files store."""
    e = entry(arch)
    if cfg is None:
        cfg = make_config(arch)
    elif isinstance(cfg, dict):  # with the entry's fixed values (cslstm-m: maneuvers), as make_config gives
        cfg = make_config(arch, **cfg)
    if spec is not None:
        cfg = with_spec(cfg, spec)
    model = e.model(cfg)
    model.arch = arch
    model.spec = spec if spec is not None else spec_of(model)
    return model


# ---------------------------------------------------------------------- command-line flags from the configs
def _flag_fields(models=None):
    """{flag name: (field, [model names])} over the ``option`` fields of the configs of ``models`` (all)."""
    out: dict = {}
    for e in (REGISTRY[n] for n in (models or REGISTRY)):
        for f in fields(e.config):
            if "help" not in f.metadata or f.name in e.fixed:
                continue
            flag = (f.metadata.get("flag") or f.name).replace("_", "-")
            out.setdefault(flag, (f, []))[1].append(e.name)
    return out


def add_model_flags(parser: argparse.ArgumentParser, models=None) -> None:
    """One flag per config field of each of ``models`` (default: all); the defaults shown are the configs',
    and a flag left unset keeps the config's default."""
    g = parser.add_argument_group("model options (each applies to the models named in its help)")
    for flag, (f, owners) in _flag_fields(models).items():
        default = f.default if f.default is not MISSING else None
        who = ", ".join(owners)
        if f.type in (bool, "bool"):
            g.add_argument(f"--{flag}", dest=f"model_{f.name}", action=argparse.BooleanOptionalAction, default=None,
                           help=f"{f.metadata['help']} [{who}; default: {'on' if default else 'off'}]")
            continue
        typ = {"int": int, "float": float, "str": str}.get(f.type, f.type) if isinstance(f.type, str) else f.type
        g.add_argument(f"--{flag}", dest=f"model_{f.name}", type=typ, default=None,
                       choices=f.metadata.get("choices"), help=f"{f.metadata['help']} [{who}; default: {default}]")


def config_from_flags(arch: str, args: argparse.Namespace, spec: SceneSpec | None = None):
    """The config of ``arch`` with the flags the user set; a set flag that ``arch`` does not have is an error."""
    e = entry(arch)
    mine = {f.name for f in fields(e.config)}
    overrides, foreign = {}, []
    for flag, (f, models) in _flag_fields().items():
        v = getattr(args, f"model_{f.name}", None)
        if v is None:
            continue
        if arch in models and f.name in mine:
            overrides[f.name] = v
        else:
            foreign.append(f"--{flag} ({', '.join(models)})")
    if foreign:
        raise ValueError(f"{', '.join(foreign)}: not an option of model {arch!r}")
    return make_config(arch, spec, **overrides)
