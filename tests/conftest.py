"""Shared fixtures: paths to ../shared/data (skipped with a reason where absent) and small data makers."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
COMMONROAD_DIR = SHARED_DATA / "ngsim-us101-commonroad"
PARTIAL_DIR = SHARED_DATA / "ngsim-us101-partial"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (CI and the team's machines have ../shared/data; "
                    "a user's own clone does not)")
    return path


@pytest.fixture(scope="session")
def commonroad_dir() -> Path:
    return need(COMMONROAD_DIR)


def partial_tracks(n_files: int = 40) -> pd.DataFrame:
    """Real NGSIM US-101 rows (../shared/data/ngsim-us101-partial, metres) as a road-frame tracks table.

    Lanes follow from the 12 ft lane width; the files carry no vehicle length, so 4.5 m is assumed."""
    files = sorted(need(PARTIAL_DIR).glob("*.csv"))[:n_files]
    df = pd.concat([pd.read_csv(f) for f in files], ignore_index=True)
    length = 4.5
    return pd.DataFrame({
        "recording": "us101", "vehicle_id": df["Vehicle_ID"].astype(np.int64), "frame": df["Frame_ID"].astype(np.int64),
        "lon": df["local_y(m)"] - length / 2, "lat": df["local_x(m)"],
        "lane": (np.floor(df["local_x(m)"] / 3.66) + 1).clip(1, 8).astype(int), "length": length, "width": 1.8,
        "vclass": 2, "speed": df["v_Vel(m)"]})


def synthetic_tracks(n_lanes=3, per_lane=4, seconds=12.0, gap=25.0, speed=20.0, recording="syn") -> pd.DataFrame:
    """Vehicles at constant speed on parallel lanes, spaced ``gap`` m, 10 Hz, all observed throughout."""
    rows = []
    frames = np.arange(0, int(seconds * 10) + 1)
    vid = 1
    for lane in range(1, n_lanes + 1):
        for k in range(per_lane):
            lon0 = -k * gap + lane * 3.0
            for f in frames:
                rows.append((recording, vid, f, lon0 + speed * f * 0.1, (lane - 0.5) * 3.66, lane, 4.5, 1.8, 2))
            vid += 1
    return pd.DataFrame(rows, columns=["recording", "vehicle_id", "frame", "lon", "lat", "lane", "length", "width",
                                       "vclass"])


def weaving_tracks(seconds: float = 40.0, n_lanes: int = 3, per_lane: int = 5, seed: int = 0) -> pd.DataFrame:
    """Synthetic freeway traffic that is not trivially constant: each vehicle has its own speed, a slow
    speed oscillation and some drift across the lane; 10 Hz, all observed throughout."""
    rng = np.random.default_rng(seed)
    df = synthetic_tracks(n_lanes=n_lanes, per_lane=per_lane, seconds=seconds, gap=30.0, speed=0.0)
    out = []
    for _, g in df.groupby("vehicle_id"):
        g = g.copy()
        t = g["frame"].to_numpy() * 0.1
        v0, amp, w = rng.uniform(15, 28), rng.uniform(0, 3), rng.uniform(0.1, 0.4)
        g["lon"] = g["lon"] + v0 * t + amp / w * np.sin(w * t)
        g["lat"] = g["lat"] + 0.4 * np.sin(rng.uniform(0.1, 0.5) * t + rng.uniform(0, 6))
        out.append(g)
    return pd.concat(out, ignore_index=True)


def random_params(n: int = 40, seed: int = 1):
    """n random predictive parameters [n, 5] (float64): means, sigmas 0.1-3.1, correlations within +-0.95."""
    import torch

    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.randn(n, 2, generator=g) * 3, torch.rand(n, 2, generator=g) * 3 + 0.1,
                      torch.rand(n, 1, generator=g) * 1.9 - 0.95], -1).double()


def two_epoch_run(d: Path, distribution: str, lr: float = 0.02) -> tuple[Path, Path, Path]:
    """Two epochs of GSTCN with ``--distribution`` on 40 s of synthetic traffic, through the CLI, in folder
    ``d``: (d, the prepared .npz, the run's last.ckpt). (At the default ``lr`` the network's outputs come
    out alike for every vehicle; a test of what differs between vehicles takes a smaller one.)"""
    from gstcn.cli import main
    from gstcn.data.ngsim import write_ngsim

    raw = d / "traffic.txt"
    write_ngsim(weaving_tracks(seconds=40.0), raw, layout="txt")
    assert main(["prepare", str(raw), "--out", str(d / "s.npz"), "--split", "random"]) == 0
    assert main(["train", "--data", str(d / "s.npz"), "--run", str(d / "run"), "--epochs", "2", "--patience", "0",
                 "--batch-size", "8", "--distribution", distribution, "--lr", str(lr)]) == 0
    return d, d / "s.npz", d / "run" / "checkpoints" / "last.ckpt"


def _tiny(tmp_path_factory, seconds):
    from gstcn.data.ngsim import write_ngsim
    from gstcn.data.prepare import prepare
    from gstcn.data.scenes import SplitConfig

    d = tmp_path_factory.mktemp("tiny")
    raw = d / "tiny.txt"
    write_ngsim(weaving_tracks(seconds=seconds), raw, layout="txt")
    ds = prepare([raw], d / "tiny.npz", split_cfg=SplitConfig(method="random", seed=0))
    return raw, d / "tiny.npz", ds


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """(raw NGSIM text file, prepared .npz, dataset) of 40 s of synthetic traffic (15 vehicles); random
    split so every split has scenes. Always available (no ../shared needed)."""
    return _tiny(tmp_path_factory, 40.0)


@pytest.fixture(scope="session")
def smallest_data(tmp_path_factory):
    """The same traffic for 14 s only (about 100 scenes): for tests that train many models."""
    return _tiny(tmp_path_factory, 14.0)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_data, tmp_path_factory):
    from gstcn.training.train import TrainConfig, train

    _, npz, _ = tiny_data
    return train(npz, tmp_path_factory.mktemp("run") / "run", train_cfg=TrainConfig(epochs=1, batch_size=16,
                                                                                     patience=0), progress=False)
