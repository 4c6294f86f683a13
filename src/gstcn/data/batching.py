"""Scenes -> padded torch batches (scenes with different numbers of vehicles: padding + masks).

Coordinates in a batch are relative to the scene origin: the centre vehicle's position at t0, road frame,
metres. Missing history points (a vehicle seen only from some point on) are filled with the vehicle's
first observed position (so its displacement input is 0 there) and flagged in ``hist_mask``; the graph
gives such points no edges. Missing future points are 0 and flagged in ``fut_mask``.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from .scenes import SceneDataset


def _fill_history(hist: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Back-fill missing history points with the next observed one (t0 is always observed), then
    forward-fill any inner holes with the previous one."""
    T = hist.shape[2]
    idx = np.where(mask, np.arange(T)[None, None, :], T - 1)
    nxt = np.minimum.accumulate(idx[..., ::-1], axis=-1)[..., ::-1]  # next observed index
    prv = np.where(mask, np.arange(T)[None, None, :], -1)
    prv = np.maximum.accumulate(prv, axis=-1)
    src = np.where(prv >= 0, prv, nxt)
    out = np.take_along_axis(hist, src[..., None].repeat(2, -1), axis=2)
    return np.nan_to_num(out)


def collate_scenes(ds: SceneDataset, idx, transform=None) -> dict[str, torch.Tensor]:
    """Padded tensors for scenes ``idx``; ``transform(g)`` may alter the gathered absolute arrays first
    (the robustness experiments delete points or vehicles there)."""
    g = ds.gather(idx)
    if transform is not None:
        g = transform(g)
    b = np.arange(len(g["centre"]))
    origin = g["hist"][b, g["centre"], -1]  # centre at t0, always observed
    hist = _fill_history(g["hist"] - origin[:, None, None, :], g["hist_mask"])
    fut = np.nan_to_num(g["fut"] - origin[:, None, None, :])
    return {
        "hist": torch.from_numpy(hist.astype(np.float32)),
        "hist_mask": torch.from_numpy(g["hist_mask"]),
        "fut": torch.from_numpy(fut.astype(np.float32)),
        "fut_mask": torch.from_numpy(g["fut_mask"] & g["veh_mask"][:, :, None]),
        "veh_mask": torch.from_numpy(g["veh_mask"]),
        "centre": torch.from_numpy(g["centre"]),
        "origin": torch.from_numpy(origin.astype(np.float64)),
        "track": torch.from_numpy(g["track"]),
        "scene": torch.from_numpy(g["scene"]),
    }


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

    def collate(self, items) -> dict[str, torch.Tensor]:
        return collate_scenes(self.ds, items, self.transform)


def scene_loader(ds: SceneDataset, indices, batch_size: int = 32, shuffle: bool = False, seed: int = 0,
                 num_workers: int = 0, transform=None) -> DataLoader:
    si = SceneIndex(ds, indices, transform)
    gen = torch.Generator().manual_seed(seed)
    return DataLoader(si, batch_size=batch_size, shuffle=shuffle, collate_fn=si.collate, generator=gen,
                      num_workers=num_workers)
