"""Pick the adapter for each input path and merge the results into one tracks table."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from .commonroad import read_commonroad
from .ngsim import read_ngsim
from .tracks import Tracks

NGSIM_SUFFIXES = {".txt", ".csv", ".gz"}


def expand_paths(paths) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, [paths] if isinstance(paths, (str, Path)) else paths):
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in NGSIM_SUFFIXES | {".xml"})
            if not files:
                raise ValueError(f"{p}: folder holds no .xml (CommonRoad) or .txt/.csv (NGSIM) files")
            out += files
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return out


def read_file(path: Path, location: str | None = None) -> Tracks:
    if path.suffix.lower() == ".xml":
        return read_commonroad(path)
    return read_ngsim(path, location=location)


def load_tracks(paths, location: str | None = None, progress=None) -> Tracks:
    """Read every file (CommonRoad .xml or NGSIM .txt/.csv, folders expanded) into one Tracks."""
    files = expand_paths(paths)
    parts = []
    for f in files:
        parts.append(read_file(f, location))
        if progress:
            progress(f)
    if len(parts) == 1:
        return parts[0]
    frames, transforms, report = [], {}, {"files": len(parts)}
    for t in parts:
        df = t.df
        clash = set(df["recording"].unique()) & set(transforms)
        if clash:  # same recording name from two files (e.g. two copies of one NGSIM file): keep apart
            src = Path(t.source.split(":", 1)[1]).stem
            df = df.assign(recording=src + "/" + df["recording"])
            t.transforms = {src + "/" + k: v for k, v in t.transforms.items()}
        frames.append(df)
        transforms.update(t.transforms)
        for k, v in t.report.items():
            if isinstance(v, (int, float)):
                report[k] = report.get(k, 0) + v
            else:
                report.setdefault(k, v)
    return Tracks(pd.concat(frames, ignore_index=True), transforms,
                  source=";".join(sorted({t.source.split(":", 1)[0] for t in parts})) + f" ({len(parts)} files)",
                  report=report)
