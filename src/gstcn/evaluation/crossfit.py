"""Cross-fitted scoring: K models, each trained with one fold of the same windows as its test split
(`gstcn prepare --folds K --fold k`), scored together as one predictor on all the windows, every window by
the one model that did not train on it (`gstcn evaluate --cross-fitted`).

Why: a leak-free test split of a small source can be a few stretches of traffic (the 18 US-101 crops: 205
test windows at 11 moments of two crops). Cross-fitting scores every window of the source once, so the
numbers rest on all of its traffic; they estimate how the training recipe does on scenes it never saw
(K models, not one).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import gaussian
from ..data.scenes import SPLITS, SceneDataset
from ..errors import ConfigError
from ..spec import spec_of

TEST = SPLITS.index("test")


class CrossFitted:
    """``members[k]`` predicts the scenes whose ``fold_of`` is k (the test split of its own training file);
    -1: a scene no fold held out (not scored)."""

    def __init__(self, members: list, fold_of: np.ndarray, name: str = "GSTCN", folds=None):
        self.members = list(members)
        # the --fold each member's run held out (members are in --checkpoint order, not necessarily 0..K-1)
        self.folds = list(range(len(self.members))) if folds is None else [int(f) for f in folds]
        self.fold_of = np.asarray(fold_of)
        self.arch = getattr(self.members[0], "arch", "gstcn")
        self.spec = spec_of(self.members[0])
        self.name = name

    def eval(self):
        for m in self.members:
            m.eval()
        return self

    def parts(self, indices) -> list[tuple[object, np.ndarray]]:
        """(member, the scenes of ``indices`` it predicts) for every member."""
        idx = np.asarray(indices)
        return [(m, idx[self.fold_of[idx] == k]) for k, m in enumerate(self.members)]


def _trained_on(checkpoint, depth: int = 0) -> list[Path]:
    """Every file a checkpoint's run trained on (``models.checkpoint.trained_on``: its data first), and those
    of the run whose weights it started from (``--init-from``), recursively."""
    from ..models.checkpoint import run_config, trained_on

    files = trained_on(checkpoint)
    cfg = run_config(checkpoint) or {}
    init = (cfg.get("train") or {}).get("init_from")
    if init and depth < 8:
        if Path(init).exists():
            files += [f for f in _trained_on(init, depth + 1) if f not in files]
        elif not cfg.get("stages"):  # (a run's stages record what its pre-training trained on)
            raise ConfigError(f"{checkpoint}: it started from {init} (--init-from), which is not there, and its "
                              "config records no stages: what that run trained on cannot be checked")
    return files


def _same_windows(a: SceneDataset, b: SceneDataset) -> bool:
    return (len(a) == len(b) and list(a.recordings) == list(b.recordings)
            and all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("sc_rec", "sc_t0", "sc_centre", "sc_n")))


def cross_fitted(checkpoints, ds: SceneDataset, data_label: str) -> tuple[CrossFitted, SceneDataset]:
    """The checkpoints as one ``CrossFitted`` predictor, and ``ds`` with its split replaced (in place) by the
    folds' test splits pooled: those windows test, the rest left out. Each checkpoint's fold is the test
    split of the file its run trained on (its run folder's config.json ``data``), which must hold exactly
    the windows of ``ds``; the folds' test splits must not overlap."""
    from ..models.checkpoint import load_model, run_config

    if len(checkpoints) < 2:
        raise ConfigError("--cross-fitted scores several checkpoints, one per fold (gstcn prepare --folds K --fold k "
                          "for k = 0..K-1, one training run on each)")
    fold_of = np.full(len(ds), -1, np.int64)
    members, settings, seen_folds = [], None, []
    holds_windows: dict[Path, bool] = {}  # per extra training file, whether it holds ds's windows (read once)
    for k, c in enumerate(checkpoints):
        cfg = run_config(c)
        if cfg is None or not cfg.get("data"):
            raise ConfigError(f"--cross-fitted: {c} has no run config naming its training data (config.json in its "
                              "run folder): its fold is unknown")
        data = Path(cfg["data"])
        if not data.exists():
            raise ConfigError(f"--cross-fitted: {c} was trained on {data}, which is not here (paths in a run's "
                              "config are read from the current folder)")
        fold = SceneDataset.load(data)
        if not _same_windows(fold, ds):
            raise ConfigError(f"--cross-fitted: {c} was trained on {data}, whose windows are not those of "
                              f"{data_label} (prepare every fold from the same files with the same options)")
        if fold.trk_split is not None:
            raise ConfigError(f"--cross-fitted: {data} has a vehicle split (ground truth per track); folds of the "
                              "time or random split only")
        split = dict(fold.meta.get("split") or {})
        if not split.get("folds"):
            raise ConfigError(f"--cross-fitted: {data} was not prepared as a fold (gstcn prepare --folds K --fold k)")
        seen_folds.append(int(split.pop("fold")))
        if settings is None:
            settings = split
        elif split != settings:
            raise ConfigError(f"--cross-fitted: {data}'s split ({split}) is not that of the first fold's ({settings}): "
                              "every fold from one --folds, --seed, --block and --fractions")
        for other in _trained_on(c)[1:]:  # extra data, pre-training: none may hold these windows
            if other not in holds_windows:  # the fold runs share their extra data: each file loaded once
                holds_windows[other] = other.exists() and _same_windows(SceneDataset.load(other), ds)
            if holds_windows[other]:
                raise ConfigError(f"--cross-fitted: {c} also trained on {other}, which holds the windows of "
                                  f"{data_label}: its fold's test windows were in its training")
        test = fold.split == TEST
        clash = test & (fold_of >= 0)
        if clash.any():
            other = checkpoints[int(fold_of[np.flatnonzero(clash)[0]])]
            raise ConfigError(f"--cross-fitted: {int(clash.sum())} test windows of {c}'s fold ({data}) are test "
                              f"windows of {other}'s too: the folds must not overlap (one --seed, --fold 0..K-1)")
        fold_of[test] = k
        members.append(load_model(c))
    if sorted(seen_folds) != list(range(int(settings["folds"]))):
        raise ConfigError(f"--cross-fitted: the checkpoints' folds are {sorted(seen_folds)}, not "
                          f"0..{settings['folds'] - 1} once each: give one run per fold, every fold")

    def kind(m):  # (model, predictive family): a per-vehicle t has no fixed dof to ask for
        if gaussian.per_vehicle_dof(m):
            return getattr(m, "arch", "?"), "student-t-vehicle"
        dof = gaussian.fixed_dof(m)
        family = "gaussian" if dof is None else "student-t-axes" if gaussian.is_axes(dof) else "student-t"
        return getattr(m, "arch", "?"), family
    kinds = {kind(m) for m in members}
    if len(kinds) > 1:
        raise ConfigError("--cross-fitted scores one recipe's models: these differ in model or predictive "
                          f"distribution ({sorted(map(str, kinds))})")
    from ..models import registry

    ds.split = np.where(fold_of >= 0, TEST, -1).astype(np.int8)
    ds.trk_split = None
    label = registry.label(getattr(members[0], "arch", "gstcn"))
    return CrossFitted(members, fold_of, f"{label} (cross-fitted, {len(members)} folds)", seen_folds), ds
