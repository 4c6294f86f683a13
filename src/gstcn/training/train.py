"""Training with PyTorch Lightning: presets, atomic checkpoints, resume, run folders, DDP.

A run folder holds everything needed to trace and re-run a result:
  config.json   model + training config, data path, data summary, package version
  checkpoints/  last.ckpt and best.ckpt (lowest validation NLL; RMSE or the last epoch with select), written
                atomically; each holds the model's registry name, config and scene spec
                (``models/checkpoint.py`` reads them)
  metrics.csv   per-epoch train/val NLL and validation RMSE per horizon, ADE, FDE (Lightning CSVLogger,
                under logs/)
Resuming (``resume=True``) continues from checkpoints/last.ckpt with optimizer, scheduler, epoch and
early-stopping state, so an interrupted run loses at most the epoch in progress.
"""
from __future__ import annotations

import datetime as dt
import errno
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.fabric.plugins import TorchCheckpointIO
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, WeightAveraging

from .. import __version__
from ..data.batching import scene_loader
from ..data.scenes import SPLITS, SceneDataset
from ..errors import ConfigError
from ..evaluation.metrics import TrajectoryMetrics
from ..gaussian import beta_weighted_nll, masked_nll, predict_with_dof
from ..models.checkpoint import load_model, run_config
from ..models.common import has_maneuvers, tilt_of
from ..models.gstcn import count_parameters
from ..models.registry import build_model, make_config, with_spec
from ..spec import LANE_WIDTH, SceneSpec


@dataclass
class TrainConfig:
    epochs: int = 60
    batch_size: int = 32
    optimizer: str = "adam"  # 'adam' or 'sgd'
    lr: float = 2e-3
    lr_step: int = 0  # epochs between lr decays (0: plateau halving on the validation NLL, or the cosine)
    lr_gamma: float = 0.5
    cosine: bool = False  # lr from `lr` down to 0 along a cosine over the epochs (instead of plateau halving)
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    patience: int = 15  # early stopping on validation NLL (0: off)
    seed: int = 0
    num_workers: int = 0
    # the recipe's ingredients (README, "The recipe"); each is recorded in config.json
    extra_data: tuple = ()  # prepared datasets whose scenes are added to training (val / test stay the main one's)
    exclude_shared_ids: bool = True  # drop extra scenes holding a vehicle id of the main val / test scenes
    keep_shared_ids_of: tuple = ()  # extra datasets exempt from that (other sites, simulated traffic)
    extra_val: bool = False  # validate on the extra datasets' own val time blocks too (not trained on)
    mirror: float = 0.0  # probability of mirroring a training scene across the direction of travel
    speed_scale: float = 0.0  # scale each training scene along the road by 1 +- up to this (speeds and gaps)
    truncate: float = 0.0  # probability of cutting a training vehicle's history to its last 1..T-1 points
    init_from: str = ""  # checkpoint whose weights start the run (fine-tuning after pre-training)
    select: str = "val_nll"  # best.ckpt: lowest val_nll, lowest val_rmse_avg (the means alone), or 'last' epoch
    ema: float = 0.0  # decay per optimizer step of an exponential moving average of the weights (0: off)
    beta_nll: float = 0.0  # training loss: each point's NLL weighted by det(Sigma)^(beta/2) (0: plain NLL)
    drop_neighbours: float = 0.0  # probability of removing each vehicle but the centre one from a training scene
    main_repeat: int = 1  # with extra_data: --data's training scenes this many times per epoch (dense scenes'
    # weight against the per-vehicle rows' sparse ones)
    smooth: float = 0.0  # probability of smoothing every track of a training scene (a less noisy tracker)
    smooth_mode: str = "apart"  # 'apart': history and future each on its own (as a causal tracker could);
    # 'whole': each track as one, as recordings are smoothed offline (the history then holds some future)


SELECT_METRICS = ("val_nll", "val_rmse_avg", "last")


PRESETS = {
    # the paper's recipe (section IV-C): SGD, lr 0.1, x0.1 every 80 epochs, 250 epochs, batch 128
    "paper": TrainConfig(epochs=250, batch_size=128, optimizer="sgd", lr=0.1, lr_step=80, lr_gamma=0.1,
                         patience=0),
    # practical default that converges in minutes on a CPU
    "default": TrainConfig(),
    "quick": TrainConfig(epochs=15, batch_size=32, patience=0),
    # the recipe that generalised best on unseen real scenes (README, "The recipe"): Adam for
    # 20 epochs with a cosine learning rate, mirror and speed augmentation, the final weights (the 25-scene
    # validation split is too small to select on), 10% of the vehicles' histories truncated, meant with
    # --extra-data (the per-vehicle NGSIM rows); 18 min on a 2-core CPU with them. Speed scaling 1 +- 0.2
    # (0.1 before: five seeds each, 0.2 better on validation for four, level for one, and on both test sites
    # on average)
    "recipe": TrainConfig(epochs=20, batch_size=32, patience=0, cosine=True, mirror=0.5, speed_scale=0.2,
                          truncate=0.1, select="last"),
}

# model options that belong to a preset's recipe, per model (a flag given on the command line wins): the
# recipe's truncated histories are meant for a model that is told which points were observed and that
# takes a vehicle seen at t0 only to move with its neighbours (README, "Results on real scenes never seen");
# the baselines get the same options, so that the comparison stays one of models, not of recipes
_ENTERING_VEHICLES = {"observed_input": True, "base_velocity": "own-or-neighbours"}
PRESET_MODEL_OPTIONS = {"recipe": {arch: dict(_ENTERING_VEHICLES) for arch in ("gstcn", "vlstm", "cslstm", "cslstm-m")}}
# and no dropout before GSTCN's output layer (the paper's 0.5 cost accuracy and calibration on held-out real
# scenes once the training data grew; README, "What each ingredient contributed"); the baselines have none
PRESET_MODEL_OPTIONS["recipe"]["gstcn"]["dropout"] = 0.0
# and every model predicts a Student-t per step (heavier tails than one Gaussian; docs/results/README.md,
# "Heavier tails": on the --extra-val validation, the rule written before its runs, it kept the means and fixed
# the calibration)
for _options in PRESET_MODEL_OPTIONS["recipe"].values():
    _options["distribution"] = "student-t"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Write each checkpoint to a temporary file in the same folder, then rename it into place, so a
    crash mid-write never leaves a truncated checkpoint behind."""

    def save_checkpoint(self, checkpoint, path, storage_options=None):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            torch.save(checkpoint, tmp)
        except (OSError, RuntimeError) as exc:  # disk full, read-only folder: name the file, leave no half of it
            tmp.unlink(missing_ok=True)
            raise OSError(f"{path}: the checkpoint could not be written ({exc}); the run's earlier checkpoints "
                          "are as they were (free space or permissions, then --resume)") from exc
        if path.name == LAST and path.exists():  # the previous epoch's stays as the fallback of a damaged last
            os.replace(path, path.with_name(PREVIOUS))
        os.replace(tmp, path)


LAST, PREVIOUS = "last.ckpt", "previous.ckpt"


def _check_writable(folder: Path) -> None:
    probe = folder / f".write-test-{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OSError(f"{folder}: checkpoints cannot be written there ({exc.strerror or exc})") from None


class EmaWeights(WeightAveraging):
    """An exponential moving average of the weights, updated after every optimizer step (Lightning's
    WeightAveraging): validation, best.ckpt and last.ckpt see the averaged weights (what evaluate, predict
    and --init-from load); the checkpoint keeps the raw weights beside them, so --resume goes on exactly."""

    def __init__(self, decay: float):
        from torch.optim.swa_utils import get_ema_avg_fn
        super().__init__(avg_fn=get_ema_avg_fn(decay))


class RunCheckpoint(ModelCheckpoint):
    """Lightning's ModelCheckpoint, for a run folder that may have been moved or copied: the paths of the
    state it resumes are re-rooted at the folder it is in now. (Lightning drops the best score so far when
    the folder differs, so a moved run's best.ckpt became the next epoch's, better or not.)"""

    @property
    def state_key(self) -> str:  # ModelCheckpoint's, so runs saved before this class resume their state
        return super().state_key.replace(type(self).__qualname__, ModelCheckpoint.__qualname__, 1)

    def load_state_dict(self, state_dict: dict) -> None:
        old = state_dict.get("dirpath")
        if old and self.dirpath and old != self.dirpath:
            def here(p):
                return os.path.join(self.dirpath, os.path.basename(p)) if p else p

            state_dict = {**state_dict, "dirpath": self.dirpath,
                          **{k: here(state_dict.get(k)) for k in ("best_model_path", "kth_best_model_path",
                                                                 "last_model_path")},
                          "best_k_models": {here(k): v for k, v in (state_dict.get("best_k_models") or {}).items()}}
        super().load_state_dict(state_dict)


def budget_seconds(max_time) -> float:
    """``--max-time`` (Lightning's forms: "DD:HH:MM:SS", a timedelta or a dict of its fields) in seconds."""
    if isinstance(max_time, dt.timedelta):
        return max_time.total_seconds()
    if isinstance(max_time, dict):
        return dt.timedelta(**max_time).total_seconds()
    parts = str(max_time).split(":")
    try:
        d, h, m, sec = (float(x) for x in parts)
    except ValueError:
        raise ConfigError(f"--max-time {max_time!r}: give DD:HH:MM:SS, e.g. 00:01:30:00") from None
    if min(d, h, m, sec) < 0:
        raise ConfigError(f"--max-time {max_time!r}: a duration, DD:HH:MM:SS")
    return dt.timedelta(days=d, hours=h, minutes=m, seconds=sec).total_seconds()


class TimeBudget(L.Callback):
    """``--max-time``: the run stops at the end of an epoch, before one that would end past the budget (at
    the mean epoch time of this call), counted from this call's start (a resumed run gets its own budget).
    Lightning's own time limit stops inside an epoch and saves that epoch as finished, so a resumed run
    skipped the rest of it. The first epoch always runs."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.start, self.epochs = None, 0

    def on_train_start(self, trainer, pl_module) -> None:
        self.start, self.epochs = time.monotonic(), 0

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self.epochs += 1
        spent = time.monotonic() - self.start
        # every process decides together (DDP: one stopping alone would leave the others waiting for it)
        stop = trainer.strategy.reduce_boolean_decision(spent + spent / self.epochs > self.seconds, all=False)
        if stop and not trainer.should_stop:
            trainer.should_stop = True
            print(f"--max-time: stopping after epoch {trainer.current_epoch + 1} ({spent:.0f} s of "
                  f"{self.seconds:.0f} s; another epoch would end past it); --resume goes on", file=sys.stderr)


class RandomState(L.Callback):
    """Keeps the random generators' states in every checkpoint and restores them on resume, so a resumed
    run draws the same dropout masks and augmentations as the uninterrupted run (the loader's order is
    fixed per epoch by ``batching.EpochShuffle``): same seed, same final weights."""

    def state_dict(self) -> dict:
        import random

        return {"torch": torch.get_rng_state(), "numpy": np.random.get_state()[1].tolist(),
                "numpy_pos": int(np.random.get_state()[2]), "python": list(random.getstate()[1])}

    def load_state_dict(self, state: dict) -> None:
        import random

        torch.set_rng_state(state["torch"])
        np.random.set_state(("MT19937", np.array(state["numpy"], np.uint32), state["numpy_pos"], 0, 0.0))
        random.setstate((3, tuple(state["python"]), None))


def clean_stale_temporaries(ckpt_dir: Path) -> list[Path]:
    """Remove the temporary checkpoint files of killed runs (``.<name>.tmp-<pid>``); one process trains a
    folder at a time (``RunLock``, taken before), so none of them belongs to a live write when a run (re)starts."""
    stale = sorted(ckpt_dir.glob(".*.tmp-*")) if ckpt_dir.exists() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def resumable_checkpoint(ckpt_dir: Path, log=None) -> Path:
    """The checkpoint to resume from: last.ckpt if it reads, else the previous epoch's (previous.ckpt),
    else a ValueError naming the files and what was wrong with them."""
    problems = []
    for name in (LAST, PREVIOUS):
        p = ckpt_dir / name
        if not p.exists():
            problems.append(f"{p}: missing")
            continue
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
            if not isinstance(ck, dict) or not {"state_dict", "epoch", "optimizer_states", "loops"} <= set(ck):
                # (a model without its training state, e.g. a calibrated one, cannot go on training)
                raise ValueError("not a training checkpoint (no state_dict / epoch / optimizer and loop states)")
        except Exception as exc:  # truncated, zero bytes, not a checkpoint
            problems.append(f"{p}: unreadable ({type(exc).__name__}: {exc})")
            continue
        if problems and log:
            log(f"resuming from {p} (epoch {ck['epoch']}): " + "; ".join(problems))
        return p
    raise ValueError("cannot resume: " + "; ".join(problems))


def epochs_done(checkpoint: Path) -> int:
    """The epochs a training checkpoint has reached: Lightning stores the index of the epoch it was saved in
    (at its end, by the run's ModelCheckpoint), and a resumed run goes on after it."""
    return int(torch.load(checkpoint, map_location="cpu", weights_only=True)["epoch"]) + 1


def has_run(run_dir: Path) -> bool:
    """Whether a run folder holds a run to resume: its last epoch's checkpoint, or the one before it (a run
    stopped while its checkpoint was being replaced holds only that: AtomicCheckpointIO)."""
    ckpt_dir = Path(run_dir) / "checkpoints"
    return (ckpt_dir / LAST).exists() or (ckpt_dir / PREVIOUS).exists()


# summary fields that say how long preparing took, not what was prepared: the same scenes prepared again differ there
_UNCOMPARED_SUMMARY = ("timing",)


def same_scenes(now: dict, then: dict) -> bool:
    """Whether two ``data.prepare.summarize`` summaries (as JSON holds them) are of the same scenes: equal on
    every field both have (a run saved by another version may summarise with other fields) but the timings."""
    now, then = json.loads(json.dumps(now, default=str)), json.loads(json.dumps(then, default=str))
    common = (set(now) & set(then)) - set(_UNCOMPARED_SUMMARY)
    return bool(common) and all(now[k] == then[k] for k in common)


def read_run_config(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: the run's config is unreadable ({exc}); it records the model and training "
                         "settings, so the run cannot be resumed without it") from exc


class PredictorModule(L.LightningModule):
    """Lightning module around any predictor of ``models/registry.py`` (``arch``; GSTCN by default): the
    training and validation steps, the optimizer and the validation metrics (RMSE per horizon, ADE, FDE
    as torchmetrics, so they are exact over batches and processes)."""

    def __init__(self, model_cfg: dict, train_cfg: dict, arch: str = "gstcn", spec: dict | None = None):
        super().__init__()
        self.save_hyperparameters()  # arch, model config and spec go into every checkpoint
        self.spec = SceneSpec.from_dict(spec) if spec else SceneSpec(hist_steps=model_cfg["hist_steps"],
                                                                   fut_steps=model_cfg["fut_steps"])
        self.model = build_model(arch, model_cfg, self.spec)
        self.tcfg = TrainConfig(**train_cfg)
        self.val_metrics = TrajectoryMetrics(self.spec)

    def forward(self, hist, hist_mask, veh_mask):
        return self.model(hist, hist_mask, veh_mask)

    def _loss_and_params(self, batch, beta: float = 0.0):
        if has_maneuvers(self.model):  # its own loss (CS-LSTM-M, GSTCN-M); the metrics read its forward
            return self.model.training_loss(batch), None
        params, dof = predict_with_dof(self.model, *batch.inputs)
        if beta:
            return beta_weighted_nll(params, batch.fut, batch.fut_mask, beta, dof), params
        return masked_nll(params, batch.fut, batch.fut_mask, dof), params

    def training_step(self, batch, _):
        batch = augment(batch, self.tcfg.mirror, self.tcfg.speed_scale, self.tcfg.truncate,
                        self.tcfg.drop_neighbours, self.tcfg.smooth, self.tcfg.smooth_mode, self.spec.order)
        loss, _ = self._loss_and_params(batch, self.tcfg.beta_nll)  # (validation: the plain NLL)
        self.log("train_nll", loss, prog_bar=True, on_step=False, on_epoch=True, batch_size=len(batch),
                 sync_dist=True)
        return loss

    def validation_step(self, batch, _):
        if has_maneuvers(self.model):
            # the NLL of what the model predicts, the mixture of its maneuvers (as ``gstcn evaluate`` scores
            # it), not its training loss: that decodes under the true maneuvers, read from the future itself
            from ..evaluation.mixture import modes_of

            mix = modes_of(self.model)(*batch.inputs)
            per, m = mix.nll(batch.fut), batch.fut_mask
            loss = torch.where(m, per, torch.zeros((), dtype=per.dtype)).sum() / m.sum().clamp(min=1)
            # the RMSE of the most probable maneuver (what ``forward`` decodes), picked from the modes already
            # decoded: the weights are p_lat x p_lon, so their argmax is the two heads' argmax (up to ties)
            best = mix.weights.argmax(0)[None, ..., None, None].expand(1, *mix.params.shape[1:])
            params = mix.params.gather(0, best)[0].to(batch.fut.dtype)
        else:
            loss, params = self._loss_and_params(batch)
        self.log("val_nll", loss, prog_bar=True, on_step=False, on_epoch=True, batch_size=len(batch),
                 sync_dist=True)
        self.val_metrics.update(params[..., :2].detach(), batch.fut, batch.fut_mask, batch.centre)

    def on_validation_epoch_end(self):
        r = self.val_metrics.compute()  # torchmetrics sums the states over processes first
        logged = {f"val_rmse_{h:g}s": v for h, v in zip(r["horizons_s"], r["rmse"])}
        logged.update(val_rmse_avg=r["rmse_avg"], val_ade=r["ade"], val_fde=r["fde"])
        self.log_dict({k: float(v) for k, v in logged.items()}, prog_bar=False)
        self.val_metrics.reset()

    def configure_optimizers(self):
        c = self.tcfg
        if c.optimizer == "sgd":
            opt = torch.optim.SGD(self.parameters(), lr=c.lr, momentum=0.9, weight_decay=c.weight_decay)
        elif c.optimizer == "adam":
            opt = torch.optim.Adam(self.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        else:
            raise ValueError(f"unknown optimizer {c.optimizer!r}")
        if c.lr_step > 0:
            sched = torch.optim.lr_scheduler.StepLR(opt, step_size=c.lr_step, gamma=c.lr_gamma)
            return {"optimizer": opt, "lr_scheduler": sched}
        if c.cosine:  # stepped once per epoch: the last epoch trains at lr (1 + cos(pi (E-1) / E)) / 2
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(c.epochs, 1))
            return {"optimizer": opt, "lr_scheduler": sched}
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=c.lr_gamma, patience=5)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "monitor": "val_nll"}}


SMALL_VALIDATION = 100  # scenes (docs/results/README.md, the speed-scaling round; scripts/val_test_agreement.py)


def validation_warning(n_val: int) -> str | None:
    """The warning for a validation split of ``n_val`` scenes, or None when it is not small: on the shared
    US-101 split (25 validation scenes) the validation RMSE ranked 25 runs unlike either test set (Spearman
    0.31) while the two test sets agreed (0.83), so model choices made on so few scenes are noise."""
    if n_val >= SMALL_VALIDATION:
        return None
    return (f"the validation split has only {n_val} scenes (< {SMALL_VALIDATION}): model choices made on it "
            f"(--select, hyperparameters) are noisy; prepare with a larger validation share where the data allow")


def augment(batch, mirror: float = 0.0, speed_scale: float = 0.0, truncate: float = 0.0,
            drop_neighbours: float = 0.0, smooth: float = 0.0, smooth_mode: str = "apart", order: str = "lane"):
    """Training-time changes of a batch that keep it a possible road scene (model frame, metres, relative
    to the centre vehicle at t0; torch's global RNG, seeded by the run):

    * ``mirror``: with this probability a scene is mirrored across the direction of travel (lat -> -lat);
      its vehicles are re-ordered so that the data's canonical order (``order``, the scene spec's: lanes left
      to right, front to back within a lane, or front to back across lanes; ``data.scenes.canonical_order``)
      holds for the mirrored scene;
    * ``speed_scale``: every scene is stretched along the road by a factor drawn from 1 +- speed_scale, so
      speeds, accelerations and gaps scale together (lateral motion unchanged);
    * ``truncate``: with this probability a vehicle other than the centre one, observed at every history
      point, keeps only its last k points (k uniform in 1..T-1), filled before them as the data pipeline
      fills a vehicle that entered sensor range during the history (``data.frame.fill_history``: the first
      observed point repeated backwards). Real recordings have such vehicles (MONA-East: 7% of them, 34%
      of the squared error at 5 s when the model has never seen one); the training scenes have none;
    * ``drop_neighbours``: each vehicle but the centre one is removed from its scene with this probability
      (masked out as padding: neither input nor loss), so that a few dense training scenes cannot be learnt
      by their exact neighbour configurations;
    * ``smooth``: with this probability every track of a scene is smoothed, its history and its future
      each on its own (nothing of the future reaches the input), as a less noisy tracker would have
      recorded it (``smooth_tracks``). NGSIM's positions jitter about six times as much from step to step
      as MONA's (median |second difference| 0.059 m in 400 US-101 test histories, 0.0096 m in 400 MONA-East
      ones), and a model that has only seen one noise level cannot tell from a history how much of its 1 s
      uncertainty is the tracker's. (Measured, not kept: docs/results/README.md, "Tracker noise and the tails".) With
      ``smooth_mode='whole'`` each track is smoothed as one, history and future together, as a recording is
      smoothed offline before it is published: there, as in MONA-East, a history is quiet and its last
      points already lie on the smooth path the vehicle went on to take (two-point CV error at 0.2 s 0.03 m
      on MONA-East against 0.10 m on NGSIM), while a history smoothed on its own ends in a one-sided fit
      whose lag under acceleration makes the next second harder, not easier, to predict. (Measured, not kept
      either: it lowered MONA-East's means, not its 1 s ellipses; docs/results/README.md, "Tracker noise and the
      tails".)"""
    if smooth:
        batch = smooth_scenes(batch, smooth, whole=smooth_mode == "whole")
    if drop_neighbours:
        batch = drop_vehicles(batch, drop_neighbours)
    if truncate:
        batch = truncate_histories(batch, truncate)
    if not mirror and not speed_scale:
        return batch
    B = len(batch)
    hist, fut = batch.hist.clone(), batch.fut.clone()
    if speed_scale:
        s = 1.0 + (torch.rand(B, 1, 1, device=hist.device) * 2 - 1) * speed_scale
        hist[..., 0] *= s
        fut[..., 0] *= s
    out = replace(batch, hist=hist, fut=fut)
    if mirror:
        flip = torch.rand(B, device=hist.device) < mirror
        if flip.any():
            hist[flip, ..., 1] *= -1
            fut[flip, ..., 1] *= -1
            out = _reorder_mirrored(replace(out, hist=hist, fut=fut), flip, order)
    return out


# kernel widths (steps) drawn per smoothed scene: 0.1-0.6 s at 5 Hz; 3 steps bring US-101's step-to-step
# jitter (median |second difference| 0.059 m in its test histories) to 0.017 m, near MONA-East's 0.010
SMOOTH_SIGMA = (0.5, 3.0)
SMOOTH_MODES = ("apart", "whole")


def local_linear(x: torch.Tensor, mask: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Each point of x [B, N, L, 2] replaced by a local linear fit through the observed points (``mask``
    [B, N, L]) with Gaussian weights of width ``sigma`` [B] steps: constant velocity is kept exactly, at
    the ends too (where a plain moving average would lag behind a moving vehicle); only the noise and
    the fastest wiggles go. A point with fewer than two observed points to fit on keeps its value."""
    L = x.shape[2]
    t = torch.arange(L, dtype=x.dtype, device=x.device)
    d = t.view(1, L) - t.view(L, 1)  # [i, j] = j - i
    w = torch.exp(-0.5 * (d.view(1, L, L) / sigma.view(-1, 1, 1).to(x.dtype)) ** 2)  # [B, i, j]
    w = w[:, None] * mask[:, :, None, :].to(x.dtype)  # [B, N, i, j]
    s0, s1, s2 = w.sum(-1), (w * d).sum(-1), (w * d * d).sum(-1)
    t0, t1 = torch.einsum("bnij,bnjc->bnic", w, x), torch.einsum("bnij,bnjc->bnic", w * d, x)
    det = s0 * s2 - s1 * s1
    ok = (det > 1e-6 * s0.clamp_min(1e-12) ** 2) & mask
    fit = (s2[..., None] * t0 - s1[..., None] * t1) / torch.where(ok, det, torch.ones_like(det))[..., None]
    return torch.where(ok[..., None], fit, x)


def smooth_tracks(hist, hist_mask, fut, fut_mask, sigma, whole: bool = False):
    """``local_linear`` on the history and on the future separately (``whole``: on each track as one, the
    history's points then fitted on future points too); the history's unobserved points are filled again
    from the smoothed observed ones as ``data.frame.fill_history`` fills them (the previous observed point,
    or the first one before it)."""
    T = hist.shape[2]
    if whole:
        both = local_linear(torch.cat([hist, fut], 2), torch.cat([hist_mask, fut_mask], 2), sigma)
        h, f = both[:, :, :T], both[:, :, T:]
    else:
        h, f = local_linear(hist, hist_mask, sigma), local_linear(fut, fut_mask, sigma)
    steps = torch.arange(T, device=hist.device).expand_as(hist_mask)
    prv = torch.where(hist_mask, steps, torch.full_like(steps, -1)).cummax(-1).values
    nxt = torch.where(hist_mask, steps, torch.full_like(steps, T - 1)).flip(-1).cummin(-1).values.flip(-1)
    src = torch.where(prv >= 0, prv, nxt)
    filled = h.gather(2, src[..., None].expand(*src.shape, 2))
    seen = hist_mask.any(-1)[..., None, None]
    return torch.where(seen, filled, hist), f


def smooth_scenes(batch, p: float, whole: bool = False):
    """``augment``'s ``smooth`` (torch's global RNG): each scene smoothed with probability p, with a kernel
    width drawn from ``SMOOTH_SIGMA``, then moved so that the centre vehicle's smoothed position at t0 is
    the origin again, as the model frame's origin is at test time."""
    B = len(batch)
    pick = torch.rand(B, device=batch.hist.device) < p
    if not pick.any():
        return batch
    lo, hi = SMOOTH_SIGMA
    sigma = lo + (hi - lo) * torch.rand(int(pick.sum()), device=batch.hist.device)
    h, f = smooth_tracks(batch.hist[pick], batch.hist_mask[pick], batch.fut[pick], batch.fut_mask[pick], sigma,
                         whole)
    origin = h[torch.arange(len(h), device=h.device), batch.centre[pick], -1][:, None, None]  # [b, 1, 1, 2]
    real = batch.veh_mask[pick][..., None, None]
    hist, fut = batch.hist.clone(), batch.fut.clone()
    hist[pick] = torch.where(real, h - origin, h)
    fut[pick] = torch.where(real & batch.fut_mask[pick][..., None], f - origin, f)
    return replace(batch, hist=hist, fut=fut)


def drop_vehicles(batch, p: float):
    """``augment``'s ``drop_neighbours`` (torch's global RNG): the centre vehicle always stays."""
    B, N = batch.veh_mask.shape
    gone = batch.veh_mask & (torch.rand(B, N, device=batch.veh_mask.device) < p)
    gone[torch.arange(B, device=gone.device), batch.centre] = False
    if not gone.any():
        return batch
    keep = ~gone
    return replace(batch, veh_mask=batch.veh_mask & keep, hist_mask=batch.hist_mask & keep[..., None],
                   fut_mask=batch.fut_mask & keep[..., None])


def truncate_histories(batch, p: float):
    """``augment``'s ``truncate`` (torch's global RNG)."""
    B, N, T = batch.hist_mask.shape
    full = batch.hist_mask.all(-1) & batch.veh_mask
    full[torch.arange(B, device=full.device), batch.centre] = False
    cut = full & (torch.rand(B, N, device=batch.hist.device) < p)
    if not cut.any():
        return batch
    first = torch.randint(1, T, (B, N), device=batch.hist.device)  # index of the first point kept
    first = torch.where(cut, first, torch.zeros_like(first))
    gone = torch.arange(T, device=batch.hist.device).view(1, 1, T) < first.unsqueeze(-1)
    start = batch.hist.gather(2, first.view(B, N, 1, 1).expand(B, N, 1, 2))
    return replace(batch, hist=torch.where(gone.unsqueeze(-1), start, batch.hist), hist_mask=batch.hist_mask & ~gone)


def _reorder_mirrored(batch, flip, order: str = "lane"):
    """The mirrored scenes' vehicles in the canonical order of the data (its spec's ``order``): ``lane``:
    lane (from lat at t0, 3.66 m lanes centred on the centre vehicle's), then front to back; ``longitudinal``:
    front to back, then left to right. Padding stays last."""
    pos = batch.hist[:, :, -1]
    inf = torch.full_like(pos[..., 0], float("inf"))
    if order == "lane":
        lane = torch.round(pos[..., 1] / LANE_WIDTH)
        key = torch.where(batch.veh_mask, lane * 1e5 - pos[..., 0].clamp(-4e4, 4e4), inf)
        perm = torch.argsort(key, dim=1, stable=True)
    elif order == "longitudinal":  # by lat, then stably by -lon: front to back, ties left to right
        by_lat = torch.argsort(pos[..., 1], dim=1, stable=True)
        key = torch.where(batch.veh_mask, -pos[..., 0], inf).gather(1, by_lat)
        perm = by_lat.gather(1, torch.argsort(key, dim=1, stable=True))
    else:
        raise ValueError(f"unknown vehicle order {order!r}")
    ar = torch.arange(perm.shape[1], device=perm.device).expand_as(perm)
    perm = torch.where(flip[:, None], perm, ar)
    take = lambda t: t.gather(1, perm.view(*perm.shape, *([1] * (t.dim() - 2))).expand_as(t))
    centre = torch.argsort(perm, dim=1).gather(1, batch.centre[:, None])[:, 0]
    return replace(batch, hist=take(batch.hist), hist_mask=take(batch.hist_mask), fut=take(batch.fut),
                      fut_mask=take(batch.fut_mask), veh_mask=take(batch.veh_mask), track=take(batch.track),
                      centre=centre)


def _load_init_weights(model, weights: dict, init: Path) -> None:
    """``--init-from``: the weights of the same arch and config, or a clear error; a Gaussian model's weights
    may start a Student-t run (its degrees of freedom, which the Gaussian has none of, start at their
    initial value and are learned in this run), and a per-step t's (or a Gaussian's) a ``student-t-vehicle``
    run (its per-vehicle offsets start at zero, so the run starts as the checkpoint's per-step t)."""
    own = model.state_dict()
    for k, w in weights.items():  # the dof's shape says which t: [F] bivariate, [F, 2] independent axes
        if k.startswith("student_dof.") and k in own and tuple(w.shape) != tuple(own[k].shape):
            raise ValueError(f"--init-from {init}: its Student-t degrees of freedom have shape {tuple(w.shape)}, this "
                             f"model's {tuple(own[k].shape)} (--distribution student-t is [F], student-t-axes [F, 2]); "
                             "train with the checkpoint's --distribution (its config.json)")
    missing, unexpected = model.load_state_dict(weights, strict=False)  # another shape mismatch still raises
    fresh = [k for k in missing if k.startswith(("student_dof.", "dof_head."))]
    if unexpected or len(fresh) < len(missing):
        raise ValueError(f"--init-from {init}: its weights do not fit this model (missing "
                         f"{[k for k in missing if k not in fresh]}, unexpected {list(unexpected)}); train with "
                         "the same model options as the checkpoint (its config.json)")
    if any(k.startswith("student_dof.") for k in fresh):
        print(f"--init-from {init}: a Gaussian model's weights; the Student-t degrees of freedom start at "
              f"{float(model.student_dof().flatten()[0].detach()):g} and are learned in this run",
              file=sys.stderr)
    if any(k.startswith("dof_head.") for k in fresh):
        print(f"--init-from {init}: a per-step model's weights; the per-vehicle dof offsets start at zero and are "
              "learned in this run", file=sys.stderr)
    tilt = tilt_of(model)
    if tilt is not None:  # fitted to that network's errors (gstcn calibrate --held-out), not to what this run makes
        tilt.clear()
        print(f"--init-from {init}: a calibrated checkpoint; its jitter tilt is left out (this run trains and "
              "validates without one; calibrate the new run again)", file=sys.stderr)


def repeat_main(train_indices, n_main: int, repeat: int) -> np.ndarray:
    """The training indices with the main dataset's scenes (indices below ``n_main``: with_extra_data puts
    the extra scenes after them) ``repeat`` times and the extra ones once (``--main-repeat``)."""
    tr = np.asarray(train_indices, np.int64)
    return np.r_[np.tile(tr[tr < n_main], repeat - 1), tr]


def with_extra_data(ds: SceneDataset, paths, exclude_shared_ids: bool = True, log=None,
                    extra_val: bool = False, keep_shared_ids_of=()) -> tuple[SceneDataset, dict]:
    """``ds`` with the scenes of the prepared datasets ``paths`` added to its train split.

    With ``exclude_shared_ids`` an extra scene is dropped if any of its vehicles has the id of a vehicle in
    ``ds``'s val or test scenes: NGSIM ids are the vehicle ids of the CommonRoad US-101 files, so the
    per-vehicle NGSIM rows would otherwise bring test vehicles' trajectories into training. (Conservative:
    ids restart per NGSIM period and site, so some unrelated scenes go too.) The datasets named in
    ``keep_shared_ids_of`` (each one of ``paths``) are exempt: another site's or a simulation's ids are
    unrelated to the main dataset's vehicles, and would lose scenes for nothing.

    With ``extra_val`` each extra dataset's own val split (its time blocks, prepared as any dataset) joins
    the validation split instead of training: the 25 US-101 validation scenes are too few to choose on
    (README). Such a scene is used only if none of its vehicle ids is in any of ``ds``'s scenes (train
    included: the same vehicle-moment may be in a CommonRoad training scene), and the rest of that val
    split is dropped, not trained on (it overlaps in time the validation scenes kept). Each extra dataset is
    checked against ``ds`` as joined so far, so a second extra neither trains on the first one's new
    validation vehicles nor validates on its training ones. Returns the joined dataset and what was added
    (recorded in the run's config)."""
    if extra_val and ds.trk_split is not None:
        raise ConfigError("--extra-val needs a time-split dataset: with a vehicle split (per-track splits) an "
                          "extra scene's tracks have no split of their own")
    same = lambda q: str(Path(q).resolve())  # a path named two ways is one dataset
    exempt = {same(k) for k in keep_shared_ids_of}
    named = {same(p) for p in paths}
    unknown = [str(k) for k in keep_shared_ids_of if same(k) not in named]
    if unknown:
        raise ConfigError(f"--keep-shared-ids {' '.join(unknown)}: not among --extra-data "
                          f"({' '.join(map(str, paths))})")
    report = {}
    for p in paths:
        exclude = exclude_shared_ids and same(p) not in exempt
        held = ds.vehicle_ids(np.r_[ds.indices("val"), ds.indices("test")]) if exclude else []
        anywhere = ds.vehicle_ids(ds.indices(None)) if extra_val else []
        ex = SceneDataset.load(p)
        if not ds.same_spec(ex):  # (concat would refuse it too, without naming the file)
            raise ConfigError(f"{p}: --extra-data prepared with another scene spec than --data ({ex.spec} against "
                              f"{ds.spec}); prepare it with the same --history / --future / --hz / --range / --order")
        method = ex.meta.get("split", {}).get("method")
        if ex.meta.get("split", {}).get("folds") and (ex.split == SPLITS.index("test")).any():
            raise ConfigError(f"{p}: a cross-validation fold file (gstcn prepare --folds K --fold k) whose test "
                              "fold --extra-data would train on (it adds every split of an extra file); give its "
                              "training split alone: python scripts/keep_split.py FILE --split train --out F.npz")
        if extra_val and (ex.trk_split is not None or method != "time"):
            raise ConfigError(f"{p}: --extra-val needs extra data prepared with the time split (gstcn prepare's "
                              f"default), not {method or 'an unknown'} split: only time blocks keep its val "
                              "scenes apart from its training ones")
        ok = (~ex.scenes_with_vehicles(held) if exclude else np.ones(len(ex), bool)) & (ex.split >= 0)
        row = {"scenes": int(len(ex))}
        if extra_val:
            own_val = ex.split == SPLITS.index("val")
            to_val = ok & own_val & ~ex.scenes_with_vehicles(anywhere)
            to_train = ok & ~own_val
            row.update(added=int(to_train.sum()), added_to_val=int(to_val.sum()),
                       dropped_own_val_sharing_ids=int((ok & own_val & ~to_val).sum()))
        else:
            to_val, to_train = np.zeros(len(ex), bool), ok
            row["added"] = int(ok.sum())
        row["dropped_sharing_ids_with_val_test"] = int((~ok & (ex.split >= 0)).sum())
        report[str(p)] = row
        keep = np.flatnonzero(to_train | to_val)
        sub = ex.subset(keep)
        if extra_val:  # (no per-track splits here: checked above)
            sub.split = np.where(to_val[keep], SPLITS.index("val"), SPLITS.index("train")).astype(ex.split.dtype)
            ds = ds.concat(sub)
        else:  # all train, every vehicle's future ground truth (also a vehicle-split extra's)
            ds = ds.concat(sub, split="train")
        if log:
            log(f"extra data {p}: {row}")
    return ds, report


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


class RunLock:
    """One training process per run folder: an exclusive lock on ``<run>/.lock`` (flock: released by the
    system when the process ends, however it ends). A second process training the same run would write
    over its checkpoints and delete its temporaries (``clean_stale_temporaries``). Taken by the launching
    process only: the other processes of a DDP run (any rank, local rank, node rank or SLURM task id other
    than 0: torchrun, Lightning's launcher, srun) train under their launcher's lock. Where the file system
    has no flock (some Lustre / NFS mounts), a run trains unlocked, as before the lock."""

    RANK_VARIABLES = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "SLURM_PROCID", "SLURM_LOCALID", "SLURM_NODEID")

    def __init__(self):
        self.file = None

    def take(self, run_dir: Path) -> None:
        if self.file is not None or not run_dir.is_dir() or any(
                os.environ.get(v, "0") not in ("", "0") for v in self.RANK_VARIABLES):
            return
        try:
            import fcntl

            f = open(run_dir / ".lock", "a")
        except (ImportError, OSError):  # no flock here (Windows), or an unwritable folder (named just after)
            return
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            f.close()
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):  # no locks on this file system
                return
            raise ConfigError(f"{run_dir}: another process is training this run (it holds {run_dir / '.lock'}); "
                              "wait for it, or choose another --run") from None
        self.file = f

    def release(self) -> None:
        if self.file is not None:
            self.file.close()  # (closing releases the lock)
            self.file = None


def train(data: str | Path, run_dir: str | Path, model_cfg=None,
          train_cfg: TrainConfig | None = None, resume: bool = False, devices="auto", accelerator: str = "auto",
          strategy: str = "auto", num_nodes: int = 1, progress: bool = True, max_time: str | None = None,
          train_indices=None, val_indices=None, extra_config: dict | None = None,
          extra_callbacks: list | None = None, arch: str = "gstcn", dataset: SceneDataset | None = None,
          epochs: int | None = None) -> Path:
    """Train a predictor (GSTCN by default; ``arch`` from models/registry.py, ``model_cfg`` its config) on a
    prepared dataset (``dataset`` when already loaded); returns the path of the best checkpoint. The
    dataset's scene spec sets the model's history and future lengths and travels with every checkpoint.

    ``resume`` continues the run folder's run with its own config (``epochs`` may extend it) from
    last.ckpt, or from the previous epoch's checkpoint where last.ckpt is damaged. One process at a time
    trains a run folder (``RunLock``)."""
    lock = RunLock()
    try:
        return _train(lock, data, run_dir, model_cfg, train_cfg, resume, devices, accelerator, strategy, num_nodes,
                      progress, max_time, train_indices, val_indices, extra_config, extra_callbacks, arch, dataset,
                      epochs)
    finally:
        lock.release()


def _train(lock: RunLock, data, run_dir, model_cfg, train_cfg, resume, devices, accelerator, strategy, num_nodes,
           progress, max_time, train_indices, val_indices, extra_config, extra_callbacks, arch, dataset,
           epochs) -> Path:
    from ..data.prepare import summarize

    run_dir = Path(run_dir)
    lock.take(run_dir)  # before anything of the run is read (a new run's folder: once it is made, below)
    ckpt_dir = run_dir / "checkpoints"
    last = ckpt_dir / LAST
    cfg_path = run_dir / "config.json"
    has_run_now = has_run(run_dir)
    if has_run_now and not resume:
        raise ValueError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --run")
    if resume and has_run_now and not cfg_path.exists():
        # the optimizer state would come back from the checkpoint and the settings from today's options
        raise ConfigError(f"{run_dir}: holds checkpoints but no config.json, the record of the run's model and "
                          "training settings; it cannot be resumed without it (start a new run, --init-from "
                          "its checkpoint)")
    saved = read_run_config(cfg_path) if resume and cfg_path.exists() else None
    clean_stale_temporaries(ckpt_dir)
    resume_from = resumable_checkpoint(ckpt_dir, log=lambda m: print(m, file=sys.stderr)) if resume and has_run_now \
        else None
    if saved is not None:
        arch = saved.get("arch", "gstcn")
        try:
            model_cfg = make_config(arch, **saved["model"])
            train_cfg = TrainConfig(**saved["train"])
        except (TypeError, KeyError) as exc:
            raise ConfigError(f"{cfg_path}: not a config this version of gstcn can resume ({exc})") from None
        print(f"resuming {run_dir} with its own settings ({cfg_path}); options given now other than --epochs "
              "are not applied", file=sys.stderr)
        if epochs is not None and not epochs >= 1:  # (said as a count, before it is weighed against the epochs done)
            raise ConfigError(f"--epochs {epochs!r}: a count of at least 1")
        if epochs is not None and epochs != train_cfg.epochs:  # extend (or shorten) a run when resuming it
            if train_cfg.cosine:  # the restored scheduler keeps its own length: the rate would restart from 0
                raise ConfigError(f"{run_dir}: a run with a cosine learning rate cannot change its epochs on "
                                  f"resume ({train_cfg.epochs} -> {epochs}); its rate is planned over "
                                  f"{train_cfg.epochs} epochs. Start a new run (--init-from its checkpoint) instead")
            done = epochs_done(resume_from) if resume_from is not None else 0
            if epochs < done:
                raise ConfigError(f"{run_dir}: --epochs {epochs} on resume, but the run has done {done} epochs "
                                  f"({resume_from.name}); give at least {done}")
            train_cfg.epochs = epochs
            saved["train"]["epochs"] = epochs
    elif resume:  # no config.json, no checkpoint: nothing of a run (a mistyped --run?); one killed before its
        # first checkpoint has its config.json and goes on above with its own settings
        raise ConfigError(f"{run_dir}: no run to resume here (no config.json, no checkpoint); check --run, or "
                          "drop --resume to start a new run")
    ds = dataset if dataset is not None else SceneDataset.load(data)
    n_main = len(ds)  # with_extra_data appends the extra scenes after --data's
    # --data's own scenes, recorded apart from the joined ones where extra data joins them (an experiment report
    # compares its --data with its runs' by this)
    main_summary = summarize(ds) if train_cfg is not None and train_cfg.extra_data and saved is None else None
    extra_report = {}
    if train_cfg is not None and train_cfg.extra_data:
        ds, extra_report = with_extra_data(ds, train_cfg.extra_data, train_cfg.exclude_shared_ids,
                                           extra_val=train_cfg.extra_val,
                                           keep_shared_ids_of=train_cfg.keep_shared_ids_of)
    if saved is not None and saved.get("data_summary") is not None:
        # a run resumed on other scenes (another file, or its file prepared again) would go on training and
        # selecting its best epoch on them while its config names the first: only the same scenes are taken
        moved = str(Path(data).resolve()) != saved.get("data")
        if not same_scenes(summarize(ds), saved["data_summary"]):
            raise ConfigError(f"{run_dir} trained on {saved.get('data')}; --data {data} holds other scenes"
                              + ("" if moved else " now (prepared again since?)") + ". Resume with the run's own "
                              "data, or start a new run (--init-from its checkpoint)")
        if moved:
            print(f"note: {run_dir}: its data {saved.get('data')} read from {data} (the same scenes)",
                  file=sys.stderr)
            saved["data"] = str(Path(data).resolve())
    spec = ds.spec
    model_cfg = with_spec(model_cfg or make_config(arch), spec)
    train_cfg = train_cfg or TrainConfig()
    if saved is None:  # recorded resolved: what a run trained on is read back from any folder (evaluate --split all)
        train_cfg = replace(train_cfg, extra_data=tuple(str(Path(p).resolve()) for p in train_cfg.extra_data),
                            keep_shared_ids_of=tuple(str(Path(p).resolve()) for p in train_cfg.keep_shared_ids_of))
    if train_cfg.select not in SELECT_METRICS:
        raise ConfigError(f"--select {train_cfg.select!r}: choose one of {', '.join(SELECT_METRICS)}")
    if not train_cfg.epochs >= 1:  # (Lightning reads -1 as no limit and 0 as nothing to train)
        raise ConfigError(f"--epochs {train_cfg.epochs!r}: a count of at least 1")
    if not 0.0 <= train_cfg.beta_nll <= 1.0:
        raise ConfigError(f"--beta-nll {train_cfg.beta_nll!r}: a power in [0, 1] (0: the plain NLL)")
    if train_cfg.beta_nll and getattr(model_cfg, "use_maneuvers", False):
        raise ConfigError("--beta-nll: a model with maneuvers trains with its own loss (NLL under the true "
                          "maneuvers)")
    if not 0.0 <= train_cfg.drop_neighbours <= 1.0:
        raise ConfigError(f"--drop-neighbours {train_cfg.drop_neighbours!r}: a probability in [0, 1] (0: off)")
    if not 0.0 <= train_cfg.smooth <= 1.0:
        raise ConfigError(f"--smooth {train_cfg.smooth!r}: a probability in [0, 1] (0: off)")
    if train_cfg.smooth_mode not in SMOOTH_MODES:
        raise ConfigError(f"--smooth-mode {train_cfg.smooth_mode!r}: choose one of {', '.join(SMOOTH_MODES)}")
    if train_cfg.smooth_mode != "apart" and not train_cfg.smooth:
        raise ConfigError(f"--smooth-mode {train_cfg.smooth_mode}: smooths nothing without --smooth P (P > 0)")
    if not 0.0 <= train_cfg.ema < 1.0:
        raise ConfigError(f"--ema {train_cfg.ema!r}: a decay in [0, 1) (0: no weight averaging)")
    if train_cfg.cosine and train_cfg.lr_step > 0:
        raise ConfigError(f"--cosine and a step schedule (lr_step {train_cfg.lr_step}) exclude each other")
    if train_cfg.extra_val and not train_cfg.extra_data:
        raise ConfigError("--extra-val takes the validation blocks of --extra-data: give --extra-data too")
    tr = ds.indices("train") if train_indices is None else train_indices
    if train_cfg.main_repeat < 1:
        raise ConfigError(f"--main-repeat {train_cfg.main_repeat!r}: a count of at least 1 (1: each scene once)")
    if train_cfg.main_repeat > 1:
        if not train_cfg.extra_data:
            raise ConfigError("--main-repeat weighs --data's scenes against --extra-data's: give --extra-data too")
        tr = repeat_main(tr, n_main, train_cfg.main_repeat)
    va = ds.indices("val") if val_indices is None else val_indices
    if len(tr) == 0:
        raise ValueError(f"{data}: the train split is empty")
    if len(va) == 0:
        raise ValueError(f"{data}: the validation split is empty; prepare with other --fractions or --split")
    small_val = validation_warning(len(va))
    if small_val:
        print(f"warning: {data}: {small_val}", file=sys.stderr)
        extra_config = {**(extra_config or {}), "warnings": [small_val]}
    L.seed_everything(train_cfg.seed, workers=True, verbose=False)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock.take(run_dir)
    if not has_run_now and has_run(run_dir):  # another process made this run since it was looked at above
        raise ConfigError(f"{run_dir}: another process started a run here meanwhile; choose another --run")
    _check_writable(ckpt_dir)  # before an epoch is trained, not when its checkpoint cannot be written
    module = PredictorModule(asdict(model_cfg), asdict(train_cfg), arch, spec.to_dict())
    stages = []
    if train_cfg.init_from and resume_from is None:
        init = Path(train_cfg.init_from)
        _load_init_weights(module.model, load_model(init).state_dict(), init)
        pc = run_config(init)  # the pre-training run's
        if pc is not None:
            stages = pc.get("stages", []) + [{k: pc.get(k) for k in ("data", "arch", "train", "parameters")}]
        else:  # a checkpoint copied out of its run folder: what it trained on is not known, and is said so
            print(f"warning: --init-from {init}: no config.json beside its run folder says what it trained on; "
                  "the run records its pre-training as unknown", file=sys.stderr)
            stages = [{"init_from": str(init), "trained_on": "unknown"}]
    if train_cfg.init_from and saved is None:
        extra_config = {**(extra_config or {}), "stages": stages + [{"data": str(Path(data).resolve()),
                                                                      "init_from": str(train_cfg.init_from)}]}
    if extra_report:
        extra_config = {**(extra_config or {}), "extra_data_added": extra_report}
    # written once every setting is checked: a resumed run's own config (its --epochs, a moved data path), or a
    # new run's (a refused call leaves the folder's config as it was)
    _write_json_atomic(cfg_path, saved if saved is not None else {
        "gstcn_version": __version__, "data": str(Path(data).resolve()), "arch": arch, "spec": spec.to_dict(),
        "model": asdict(model_cfg),
        "train": asdict(train_cfg), "parameters": count_parameters(module.model),
        "data_summary": summarize(ds), **({"main_data_summary": main_summary} if main_summary else {}),
        **(extra_config or {})})
    callbacks = [
        # last.ckpt after every epoch (a monitored callback's save_last only writes when the metric improves,
        # which left the final epoch off the disk and made --resume of a finished run retrain it)
        RunCheckpoint(dirpath=ckpt_dir, filename="last", monitor=None, save_top_k=1, every_n_epochs=1,
                      enable_version_counter=False),
    ]
    if train_cfg.select != "last":  # (with 'last', best.ckpt is copied from last.ckpt when the run ends)
        callbacks.insert(0, RunCheckpoint(dirpath=ckpt_dir, filename="best", monitor=train_cfg.select, mode="min",
                                          save_top_k=1, enable_version_counter=False))
    if train_cfg.ema:
        callbacks.append(EmaWeights(train_cfg.ema))
    callbacks += [RandomState()] + list(extra_callbacks or [])
    if train_cfg.patience > 0:
        callbacks.append(EarlyStopping(monitor="val_nll", mode="min", patience=train_cfg.patience))
    if max_time is not None:  # at epoch ends (TimeBudget), not Lightning's limit inside an epoch
        callbacks.append(TimeBudget(budget_seconds(max_time)))
    trainer = L.Trainer(
        default_root_dir=run_dir, max_epochs=train_cfg.epochs, accelerator=accelerator, devices=devices,
        strategy=strategy, num_nodes=num_nodes, gradient_clip_val=train_cfg.grad_clip or None,
        callbacks=callbacks, plugins=[AtomicCheckpointIO()], enable_progress_bar=progress,
        # a resumed run logs into the next version folder: the metrics written before the interruption stay
        logger=L.pytorch.loggers.CSVLogger(run_dir, name="logs", version=len(list((run_dir / "logs").glob("version_*")))
                                           if (run_dir / "logs").exists() else 0), log_every_n_steps=1,
        enable_model_summary=False, deterministic=False)
    train_loader = scene_loader(ds, tr, train_cfg.batch_size, shuffle=True, seed=train_cfg.seed,
                                num_workers=train_cfg.num_workers)
    val_loader = scene_loader(ds, va, 256)
    trainer.fit(module, train_loader, val_loader, ckpt_path=str(resume_from) if resume_from else None)
    best = ckpt_dir / "best.ckpt"
    if train_cfg.select == "last":
        if trainer.is_global_zero and last.exists():
            tmp = best.with_name(f".{best.name}.tmp-{os.getpid()}")  # atomic, as every checkpoint write
            shutil.copyfile(last, tmp)
            os.replace(tmp, best)
        trainer.strategy.barrier()  # every process returns the copied best.ckpt
    return best if best.exists() else last


__all__ = ["PRESETS", "PredictorModule", "TrainConfig", "load_model", "train"]  # load_model: models/checkpoint.py
