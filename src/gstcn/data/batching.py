"""Scenes -> padded, typed torch batches (scenes with different numbers of vehicles: padding + masks).

A :class:`SceneBatch` is in the model frame (``data/frame.py``: road-frame metres relative to each scene's
centre vehicle at t0). Missing history points are filled as ``fill_history`` describes and flagged in
``hist_mask``; missing future points are 0 and flagged in ``fut_mask``.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from .frame import to_model_frame
from .scenes import SceneDataset


@dataclass
class SceneBatch:
    """B scenes padded to N vehicles, T history and F future points (model frame, metres)."""

    hist: torch.Tensor  # float32 [B, N, T, 2]
    hist_mask: torch.Tensor  # bool [B, N, T]: observed
    fut: torch.Tensor  # float32 [B, N, F, 2]
    fut_mask: torch.Tensor  # bool [B, N, F]: observed (and a real vehicle)
    veh_mask: torch.Tensor  # bool [B, N]: a real vehicle, not padding
    centre: torch.Tensor  # int64 [B]: index of the centre vehicle
    origin: torch.Tensor  # float64 [B, 2]: the centre vehicle at t0, road frame (metres)
    track: torch.Tensor  # int64 [B, N]: track index in the dataset (-1 padding)
    scene: torch.Tensor  # int64 [B]: scene index in the dataset

    def to(self, device) -> SceneBatch:
        return SceneBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __len__(self) -> int:
        return int(self.centre.shape[0])

    @property
    def inputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What every predictor's forward takes: (hist, hist_mask, veh_mask)."""
        return self.hist, self.hist_mask, self.veh_mask


def collate_scenes(ds: SceneDataset, idx, transform=None) -> SceneBatch:
    """Padded tensors for scenes ``idx``; ``transform(g)`` may alter the gathered absolute arrays first
    (the robustness experiments delete points or vehicles there)."""
    g = ds.gather(idx)
    if transform is not None:
        g = transform(g)
    hist, origin, fut = to_model_frame(g["hist"], g["hist_mask"], g["centre"], future=g["fut"])
    return SceneBatch(
        hist=torch.from_numpy(hist.astype(np.float32)),
        hist_mask=torch.from_numpy(g["hist_mask"]),
        fut=torch.from_numpy(fut.astype(np.float32)),
        fut_mask=torch.from_numpy(g["fut_mask"] & g["veh_mask"][:, :, None]),
        veh_mask=torch.from_numpy(g["veh_mask"]),
        centre=torch.from_numpy(g["centre"]),
        origin=torch.from_numpy(origin.astype(np.float64)),
        track=torch.from_numpy(g["track"]),
        scene=torch.from_numpy(g["scene"]),
    )


class SceneIndex(Dataset):
    """A torch Dataset over scene indices; batches are gathered in one vectorised call by the collate."""

    def __init__(self, ds: SceneDataset, indices, transform=None):
        self.ds = ds
        self.indices = np.asarray(indices, np.int64)
        self.transform = transform

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> int:
        return int(self.indices[i])

    def collate(self, items) -> SceneBatch:
        return collate_scenes(self.ds, items, self.transform)


class EpochShuffle(torch.utils.data.Sampler):
    """A new order every epoch that depends only on (seed, epoch): Lightning calls ``set_epoch`` before
    each epoch, so a run resumed at epoch k sees the same order of scenes as an uninterrupted one (a
    generator that advances would restart from epoch 0's order after a resume)."""

    def __init__(self, n: int, seed: int = 0):
        self.n, self.seed, self.epoch = n, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return iter(torch.randperm(self.n, generator=g).tolist())


def scene_loader(ds: SceneDataset, indices, batch_size: int = 32, shuffle: bool = False, seed: int = 0,
                 num_workers: int = 0, transform=None) -> DataLoader:
    si = SceneIndex(ds, indices, transform)
    sampler = EpochShuffle(len(si), seed) if shuffle else None
    return DataLoader(si, batch_size=batch_size, sampler=sampler, collate_fn=si.collate, num_workers=num_workers)
