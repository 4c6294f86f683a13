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
