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
    unknown = [st.get("init_from") for st in cfg.get("stages") or [] if st.get("trained_on") == "unknown"]
    if unknown:
        raise ConfigError(f"{checkpoint}: its run started from {unknown[0]}, a checkpoint without its run's "
                          "config: what that pre-training trained on cannot be checked")
    init = (cfg.get("train") or {}).get("init_from")
    if init and depth < 8:
        if Path(init).exists():
            if run_config(init) is None:
                raise ConfigError(f"{checkpoint}: it started from {init} (--init-from), which has no config.json "
                                  "beside its run folder: what that run trained on cannot be checked")
            files += [f for f in _trained_on(init, depth + 1) if f not in files]
        elif not cfg.get("stages"):  # (a run's stages record what its pre-training trained on)
            raise ConfigError(f"{checkpoint}: it started from {init} (--init-from), which is not there, and its "
                              "config records no stages: what that run trained on cannot be checked")
    return files


def window_keys(ds: SceneDataset, idx) -> set:
    """(recording, t0, centre vehicle id) of the scenes ``idx``: a window's identity across prepared files
    (a fold file and a subset of it number their scenes differently, but not these)."""
    idx = np.asarray(idx, dtype=np.int64)
    vid = ds.trk_vid[ds.members[ds.sc_off[idx] + ds.sc_centre[idx]]]
    rec = np.asarray(ds.recordings, dtype=object)[ds.sc_rec[idx]]
    return set(zip(rec.tolist(), ds.sc_t0[idx].tolist(), vid.tolist()))


def trained_on_windows(checkpoint, ds: SceneDataset, idx, cache: dict | None = None,
                       own_splits: tuple[str, ...] = ("train", "val")) -> tuple[Path, int] | None:
    """(the first file, how many) where ``checkpoint``'s run trained on any of the windows ``idx`` of ``ds``,
    or None: its own ``--data`` through its train and val splits, every other file it or its pre-training
    trained on (``_trained_on``) through every scene in a split, as ``--extra-data`` adds them (``own_splits``:
    the splits of its own data counted as seen; the validation split chose its best epoch). Refused where
    no config says what it trained on or such a file is not there. ``cache``: {path: its window keys}, for
    runs that share their extra data."""
    from ..models.checkpoint import run_config

    files = _trained_on(checkpoint)
    if not files:
        raise ConfigError(f"{checkpoint}: no config.json beside its run folder says what it trained on, so "
                          "its windows cannot be shown to be held out")
    cache = {} if cache is None else cache
    own = (run_config(checkpoint) or {}).get("data")
    own = Path(own).resolve() if own else None
    wanted = window_keys(ds, idx)
    for f in files:
        key = (str(f), own_splits if f == own else None)
        if key not in cache:
            if not f.exists():
                raise ConfigError(f"{checkpoint}: it trained on {f}, which is not there to check against")
            other = SceneDataset.load(f)
            seen = np.concatenate([other.indices(sp) for sp in own_splits]) if f == own else other.indices(None)
            cache[key] = window_keys(other, seen)
        shared = wanted & cache[key]
        if shared:
            return f, len(shared)
    return None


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
    keys: dict = {}  # per training file, the window keys it trained on (the fold runs share their extra data)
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
        test = fold.split == TEST
        # its own fold file's train and val, its extra data, its pre-training: none may hold its test windows
        leak = trained_on_windows(c, fold, np.flatnonzero(test), keys)
        if leak:
            raise ConfigError(f"--cross-fitted: {c} also trained on {leak[0]}, which holds {leak[1]} of the windows "
                              f"of {data_label}: its fold's test windows were in its training")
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
