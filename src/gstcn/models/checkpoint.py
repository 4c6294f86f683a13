"""Open a trained model without the training stack: a live stack that loads a checkpoint imports torch and
this package's models, never Lightning.

A checkpoint (written by ``training/train.py`` through Lightning) holds ``hyper_parameters`` = {arch,
model_cfg, spec, ...} and the weights under ``state_dict`` with the prefix ``model.``. It is read with
``torch.load(weights_only=True)``: plain containers and tensors only, so opening a file runs no pickled code.
"""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import torch

from ..errors import ConfigError
from ..spec import SceneSpec
from .registry import build_model

STATE_PREFIX = "model."  # the Lightning module keeps the predictor as its attribute ``model``


def read_checkpoint(checkpoint: str | Path, map_location="cpu") -> dict:
    checkpoint = Path(checkpoint)
    if not checkpoint.exists():
        raise FileNotFoundError(f"{checkpoint}: no such checkpoint")
    try:
        ck = torch.load(checkpoint, map_location=map_location, weights_only=True)
    except Exception as exc:
        # torch's own message advises weights_only=False, which would run the file's code: only its first line
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        if isinstance(exc, pickle.UnpicklingError):  # torch's text here advises weights_only=False
            first = ("not a pickle of tensors and plain values (another file, e.g. a run's config.json, or one "
                     "holding objects, which are not loaded: that would run code the file names)")
        raise ValueError(f"{checkpoint}: not a readable checkpoint (a file torch.save wrote, holding weights "
                         f"only): {type(exc).__name__}: {first}") from exc
    if not isinstance(ck, dict) or "hyper_parameters" not in ck or "state_dict" not in ck:
        raise ValueError(f"{checkpoint}: not a gstcn checkpoint (no hyper_parameters / state_dict)")
    return ck


def run_config(checkpoint: str | Path) -> dict | None:
    """The config.json of the run that wrote ``checkpoint`` (``training/train.py`` keeps checkpoints in
    ``<run>/checkpoints/``), or None for a checkpoint copied out of its run folder; a config that is not
    JSON is named."""
    path = Path(checkpoint).resolve().parent.parent / "config.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"{path}: the run config of {checkpoint} is not JSON ({exc})") from exc


def spec_from_hparams(hp: dict) -> SceneSpec:
    """The checkpoint's scene spec; checkpoints from before the spec existed imply one from the model config
    (their history and future lengths, at the default rate, which was then the only one)."""
    if hp.get("spec"):
        return SceneSpec.from_dict(hp["spec"])
    cfg = hp.get("model_cfg") or {}
    return SceneSpec(**{k: cfg[k] for k in ("hist_steps", "fut_steps") if k in cfg})


def load_model(checkpoint: str | Path, map_location="cpu"):
    """The trained predictor (GSTCN or a baseline) in eval mode, with ``.arch`` and ``.spec``."""
    ck = read_checkpoint(checkpoint, map_location)
    hp = ck["hyper_parameters"]
    model = build_model(hp.get("arch", "gstcn"), dict(hp["model_cfg"]), spec_from_hparams(hp))
    state = {k[len(STATE_PREFIX):]: v for k, v in ck["state_dict"].items() if k.startswith(STATE_PREFIX)}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"{checkpoint}: weights do not fit the model its config describes: {exc}") from exc
    return model.eval()


def trained_on(checkpoint) -> list[Path]:
    """The files a checkpoint's run trained on, from its run folder's config.json (``data`` first, ``train.
    extra_data``, every stage's ``data`` and ``train.extra_data``: a pre-training run's), each once; relative
    paths are read from the current folder. [] where the run folder has no config (a checkpoint copied on its
    own)."""
    cfg = run_config(checkpoint)
    if cfg is None:
        return []
    files = [cfg.get("data")] + list((cfg.get("train") or {}).get("extra_data") or [])
    for st in cfg.get("stages") or []:  # the last stage is this run itself (its data again): kept once
        files += [st.get("data")] + list((st.get("train") or {}).get("extra_data") or [])
    out: list[Path] = []
    for f in files:
        if f and Path(f).resolve() not in out:
            out.append(Path(f).resolve())
    return out
