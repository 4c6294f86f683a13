"""The reader registry: pick the adapter for each input path and merge the results into one tracks table.

Adding a source format: write an adapter that returns :class:`~gstcn.data.tracks.Tracks` (road frame,
metres, 10 Hz frames, a transform back to the source per recording) and add a :class:`Reader` to
``READERS``; ``gstcn prepare``, ``replay`` and the experiments then read it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd

from ..errors import DataError
from .tracks import LANE_NUMBERINGS, ROAD_FRAMES, START_TOLERANCE_MS, Tracks


@dataclass(frozen=True)
class Reader:
    name: str
    suffixes: tuple[str, ...]  # file name endings it takes (lower case)
    read: Callable[..., Tracks]  # read(path, **options) -> Tracks; errors name the file, line and field

    def can_read(self, path: Path) -> bool:
        # by name only: a file that claims a format gets that reader's precise error if it is not one
        return path.name.lower().endswith(self.suffixes)


def _read_commonroad(path, road_frame: str = ROAD_FRAMES[0], lanes: str = LANE_NUMBERINGS[0], **_):
    from .commonroad import read_commonroad

    return read_commonroad(path, road_frame=road_frame, lanes=lanes)


def _read_ngsim(path, location: str | None = None, **_):
    from .ngsim import read_ngsim

    return read_ngsim(path, location=location)


READERS: tuple[Reader, ...] = (
    Reader("commonroad", (".xml",), _read_commonroad),
    Reader("ngsim", (".txt", ".csv", ".txt.gz", ".csv.gz"), _read_ngsim),
)


# ``Tracks.source``: "kind:path" from one file, "kind[;kind...] (N files)" from several (joined_source)
_FILES_SUFFIX = re.compile(r" \(\d+ files\)$")


def source_kinds(source: str | None) -> set[str]:
    """The readers (``Reader.name``) that made data whose ``Tracks.source`` is ``source``."""
    return {part.split(":", 1)[0] for part in _FILES_SUFFIX.sub("", source or "").split(";") if part}


def joined_source(sources: list[str]) -> str:
    """``Tracks.source`` of the tracks of several files, from each file's own."""
    return ";".join(sorted(set().union(*map(source_kinds, sources)))) + f" ({len(sources)} files)"


def reads_lanelets(source: str | None) -> bool:
    """Whether data whose ``Tracks.source`` is ``source`` came, at least in part, through the CommonRoad
    reader: the one ``road_frame`` and ``lanes`` apply to."""
    return "commonroad" in source_kinds(source)


def reader_for(path: Path) -> Reader:
    for r in READERS:
        if r.can_read(path):
            return r
    raise DataError(f"{path}: no reader for this file ({_kinds()})")


def _kinds() -> str:
    return "; ".join(f"{r.name}: {', '.join(r.suffixes)}" for r in READERS)


def _folder_files(folder: Path) -> list[Path]:
    """The files a reader takes in ``folder`` and its subfolders (a dataset's root, e.g. MONA's with one
    folder per site), by path; hidden files and folders (``.git``, ``.ipynb_checkpoints``) left out."""
    files = []
    for f in folder.rglob("*"):
        rel = f.relative_to(folder).parts
        if any(part.startswith(".") for part in rel) or not f.is_file():
            continue
        if any(r.can_read(f) for r in READERS):
            files.append(f)
    return sorted(files)


def expand_paths(paths) -> list[Path]:
    """The files of ``paths``: files as given, folders searched with their subfolders."""
    out: list[Path] = []
    for p in map(Path, [paths] if isinstance(paths, (str, Path)) else paths):
        if p.is_dir():
            files = _folder_files(p)
            if not files:
                raise DataError(f"{p}: folder (with its subfolders) holds no file a reader takes ({_kinds()})")
            out += files
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return out


def read_file(path: Path, location: str | None = None, road_frame: str = ROAD_FRAMES[0],
              lanes: str = LANE_NUMBERINGS[0]) -> Tracks:
    return reader_for(Path(path)).read(Path(path), location=location, road_frame=road_frame, lanes=lanes)


def _rename_to_known_starts(t: Tracks, starts: dict[str, int], sites: dict[str, str]) -> None:
    """Name each recording of ``t`` as an earlier part's recording of its site that started within
    START_TOLERANCE_MS of it (per-vehicle NGSIM files of one period whose Global_Time has a millisecond of
    jitter: their names, from their own earliest start, differ by that millisecond)."""
    rename = {}
    for rec, s in t.starts.items():
        near = [k for k, s0 in starts.items() if sites.get(k) == t.sites.get(rec) and abs(s0 - s) <= START_TOLERANCE_MS]
        if near and rec not in near:
            rename[rec] = min(near, key=lambda k: abs(starts[k] - s))
    if rename:
        t.df = t.df.assign(recording=t.df["recording"].map(lambda r: rename.get(r, r)))
        for d in (t.transforms, t.sites, t.starts):
            for old, new in rename.items():
                d[new] = d.pop(old)


def load_tracks(paths, location: str | None = None, progress=None, road_frame: str = ROAD_FRAMES[0],
                lanes: str = LANE_NUMBERINGS[0]) -> Tracks:
    """Read every file (folders expanded) into one Tracks.

    ``road_frame`` (one of tracks.ROAD_FRAMES) and ``lanes`` (lanelets or geometry: how lanes are numbered) are for
    readers of sources with lane geometry (CommonRoad); NGSIM files
    are straight by construction (Local_X / Local_Y) and keep their own frame. Parts with the same recording
    name are joined into one recording where their reader says they are consecutive pieces of it
    (``Tracks.stitchable``: MONA's files) and their transforms agree; otherwise (e.g. two copies of one
    NGSIM file) they are kept apart under names prefixed by their file."""
    files = expand_paths(paths)
    parts = []
    for f in files:
        parts.append(read_file(f, location, road_frame, lanes))
        if progress:
            progress(f)
    if len(parts) == 1:
        return parts[0]
    frames, transforms, sites, starts, report = [], {}, {}, {}, {"files": len(parts)}
    stitched: set[str] = set()
    for t in parts:
        if t.stitchable and t.starts:
            _rename_to_known_starts(t, starts, sites)
        df = t.df
        clash = set(df["recording"].unique()) & set(transforms)
        joinable = t.stitchable and all(transforms[r].same_as(t.transforms[r]) for r in clash)
        if clash and joinable:
            stitched |= clash
        elif clash:  # same recording name from two files (e.g. two copies of one NGSIM file): keep apart
            src, k = Path(t.source.split(":", 1)[1]).stem, 2
            while any(src + "/" + r in transforms for r in t.transforms):  # a third copy: stem#2/..., ...
                src, k = f"{Path(t.source.split(':', 1)[1]).stem}#{k}", k + 1
            df = df.assign(recording=src + "/" + df["recording"])
            t.transforms = {src + "/" + k: v for k, v in t.transforms.items()}
            t.sites = {src + "/" + k: v for k, v in t.sites.items()}
            t.starts = {src + "/" + k: v for k, v in t.starts.items()}
        frames.append(df)
        for k, v in t.transforms.items():
            transforms.setdefault(k, v)
        for k, v in t.sites.items():
            sites.setdefault(k, v)
        for k, v in t.starts.items():
            starts.setdefault(k, v)
        for k, v in t.report.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not k.endswith("_s"):
                report[k] = report.get(k, 0) + v
            else:
                report.setdefault(k, v)
    report["recordings_joined_from_consecutive_files"] = len(stitched)
    df = pd.concat(frames, ignore_index=True)
    if stitched:  # the joined pieces must not hold one vehicle twice at one frame
        from .tracks import finalize_tracks

        df = finalize_tracks(df, "joined recordings", report)
    return Tracks(df, transforms, source=joined_source([t.source for t in parts]), report=report, sites=sites,
                  starts=starts)

