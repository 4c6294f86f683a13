"""NGSIM reader for both published layouts (see ../shared/notes/data-formats.md).

1. original text files: whitespace separated, no header, 18 columns, feet
2. US DOT open-data CSV: header, 25 columns, one ``Location`` column holding all sites, feet
3. per-vehicle rows in metres (``../shared/data/ngsim-us101-partial``: header with ``local_x(m)``,
   ``local_y(m)``, no lane, length or class): lanes from the 12 ft lane width (lane 1 leftmost), length
   4.5 m and class 2 (car) assumed; the files of one folder are consecutive pieces of one recording per
   original 15-minute file and are joined (site ``us-101-partial``)

Both become a :class:`~gstcn.data.tracks.Tracks` table in the road frame, metres, vehicle centres.
Vehicle ids restart per original 15-minute file, so a recording is keyed by
(Location, Global_Time - 100 ms * Frame_ID): that difference is the start time of the original file.
"""
from __future__ import annotations

import io
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import DataError
from .tracks import FEET, START_TOLERANCE_MS, SourceTransform, Tracks, finalize_tracks

TXT_COLUMNS = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
               "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
               "Following", "Space_Headway", "Time_Headway"]
CSV_EXTRA = ["O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement", "Location"]
REQUIRED = ["Vehicle_ID", "Frame_ID", "Global_Time", "Local_X", "Local_Y", "v_Length", "v_Width", "v_Class",
            "Lane_ID"]


def ngsim_transform() -> SourceTransform:
    # lon = 0.3048 * Local_Y (front bumper -> centre handled by front_bumper), lat = 0.3048 * Local_X
    return SourceTransform(np.array([[0.0, FEET], [FEET, 0.0]]), np.zeros(2), front_bumper=True,
                           units="ft", axes=("Local_X", "Local_Y"))


def partial_transform() -> SourceTransform:
    """The per-vehicle files' own frame: ``local_x(m)`` across, ``local_y(m)`` along (the front bumper), in
    metres: predictions go back in the file's units, not the feet its rows are converted to on reading."""
    return SourceTransform(np.array([[0.0, 1.0], [1.0, 0.0]]), np.zeros(2), front_bumper=True, units="m",
                           axes=("local_x", "local_y"))


def _open_bytes(path: Path):
    """The file's bytes, gunzipped where it is compressed (NGSIM ships ``.txt.gz`` / ``.csv.gz``)."""
    import gzip

    with open(path, "rb") as fh:
        gz = fh.read(2) == b"\x1f\x8b"
    return gzip.open(path, "rb") if gz else open(path, "rb")


def open_text(path: Path):
    """The file as text (``_open_bytes``), a UTF-8 byte order mark dropped, undecodable bytes replaced (the
    numeric checks then name the line)."""
    return io.TextIOWrapper(_open_bytes(path), encoding="utf-8-sig", errors="replace")


def _stem(path: Path) -> str:
    """The file name without its extensions (``trajectories-0750am-0805am.txt.gz`` -> ``...-0805am``)."""
    name = path.name[:-3] if path.name.lower().endswith(".gz") else path.name
    return Path(name).stem


# a line holding nothing but whitespace: the first of a block, and any after a newline (a search for the
# newline first: a pattern starting with ^ is tried at every byte, ten times slower)
_BLANK_FIRST = re.compile(rb"[ \t\r\f\v]*(?=\n|\Z)")
_BLANK_NEXT = re.compile(rb"\n[ \t\r\f\v]*(?=\n|\Z)")
BLOCK_BYTES = 1 << 23  # bytes read from the file at a time


class _CleanLines(io.RawIOBase):
    """The file's bytes as a stream: gunzipped where compressed, without a UTF-8 byte order mark, bare-CR
    line ends (classic Mac) made newlines, lines holding only whitespace dropped; read block by block, so a
    whole US DOT CSV (1.5 GB) is never held. ``blank`` collects the file's line numbers (1-based) of the
    dropped lines as the reader goes, ``lines`` counts the lines seen."""

    def __init__(self, path: Path):
        self.path = path
        self.fh = _open_bytes(path)
        try:
            head = self.fh.read(3)
        except (OSError, EOFError) as exc:
            raise DataError(f"{self.path}: damaged gzip file: {exc}") from None
        # cr_only: None until a line end shows which (bare CR, classic Mac: no newline, a CR inside a block)
        self.cr_only, self.eof = None, False
        self.tail = head[3:] if head.startswith(b"\xef\xbb\xbf") else head  # the start of a line not ended yet
        self.out, self.pos, self.end = b"", 0, 0  # cleaned bytes; out[pos:end] not handed out yet
        self.blank: list[int] = []
        self.lines = 0

    def readable(self) -> bool:
        return True

    def _fill(self) -> None:
        try:
            block = self.fh.read(BLOCK_BYTES)
        except (OSError, EOFError) as exc:
            raise DataError(f"{self.path}: damaged gzip file: {exc}") from None
        data = self.tail + block
        if self.cr_only is None:  # (a CR at the very end of what is read may be half of a CRLF)
            if b"\n" in data:
                self.cr_only = False
            elif b"\r" in (data if not block else data[:-1]):
                self.cr_only = True
        if self.cr_only:
            data = data.replace(b"\r", b"\n")
        end = data.rfind(b"\n") + 1 if block else len(data)  # hold back the last line until its end is read
        self.tail, self.eof = (data[end:], False) if block else (b"", True)
        first = _BLANK_FIRST.match(data, 0, end) if end else None
        spans = ([(0, min(first.end() + 1, end))] if first else []) + [
            (m.start() + 1, min(m.end() + 1, end)) for m in _BLANK_NEXT.finditer(data, 0, end) if m.start() + 1 < end]
        pieces, prev, line = [], 0, self.lines + 1  # prev: the end of the last blank line; line: prev's line
        for a, b in spans:  # (the end after the final newline is no line)
            line += data.count(b"\n", prev, a)
            self.blank.append(line)
            pieces.append(data[prev:a])
            prev = b
            line += 1
        self.lines += data.count(b"\n", 0, end) + (1 if self.eof and data and not data.endswith(b"\n") else 0)
        if pieces:
            pieces.append(data[prev:end])
            self.out = b"".join(pieces)
            self.end = len(self.out)
        else:  # the block as read (no copy)
            self.out, self.end = data, end
        self.pos = 0

    def readinto(self, b) -> int:
        while self.pos >= self.end:
            if self.eof:
                return 0
            self._fill()
        n = min(len(b), self.end - self.pos)
        b[:n] = memoryview(self.out)[self.pos:self.pos + n]
        self.pos += n
        return n

    def close(self) -> None:
        self.fh.close()
        super().close()

    def file_line(self, k) -> np.ndarray:
        """The file's line number of the k-th line handed out (1-based, blank lines skipped)."""
        blank = np.asarray(self.blank, np.int64)
        return np.asarray(k, np.int64) + np.searchsorted(blank - np.arange(len(blank)), k, side="right")


CHUNK_ROWS = 200_000  # rows parsed at a time (25 columns of them: about 40 MB)


def _table(path: Path, header: bool, select=None, **kw) -> pd.DataFrame:
    """pandas.read_csv on the file's cleaned bytes (``_CleanLines``: streamed, undecodable bytes replaced,
    the numeric checks then name the line); a malformed line is an error naming the file and line. Column
    ``_line`` holds each row's line number in the file, for the errors of later checks. ``select`` (chunk
    -> chunk) cuts every chunk of ``CHUNK_ROWS`` rows as it is parsed (columns, rows of one site), so memory
    follows what is kept, not the file."""
    parts, done = [], 0
    src = _CleanLines(path)
    try:
        with warnings.catch_warnings():
            # a column of mixed types in a chunk is the numeric checks' to name by line, not pandas' DtypeWarning
            warnings.simplefilter("ignore", pd.errors.DtypeWarning)
            # in chunks, each cut to what ``select`` keeps before the next is parsed: a whole US DOT CSV (25
            # columns, 11.8 M rows) as one frame would take GBs
            for chunk in pd.read_csv(io.BufferedReader(src, BLOCK_BYTES), engine="c", skip_blank_lines=True,
                                     chunksize=CHUNK_ROWS, header=0 if header else None, encoding="utf-8",
                                     encoding_errors="replace", **kw):
                n = len(chunk)
                some = chunk.notna().any(axis=1).to_numpy()  # (before _line: a row of NaNs alone, ",,,", is no row)
                # the k-th non-blank line (the header the first) is the chunk's row k - 1 - header - done
                chunk["_line"] = src.file_line(np.arange(done + 1, done + n + 1) + (1 if header else 0))
                done += n
                chunk = chunk[some] if not some.all() else chunk
                parts.append(select(chunk) if select is not None else chunk)
    except pd.errors.ParserError as exc:
        # pandas counts the lines it was given; name the file's own line (blank lines were taken out)
        msg = re.sub(r"line (\d+)", lambda m: f"line {int(src.file_line(int(m[1])))}" if int(m[1]) > 0
                     else m[0], str(exc))
        raise DataError(f"{path}: malformed line: {msg}") from None
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: no data rows") from None
    finally:
        src.close()
    n_rows = src.lines - len(src.blank) - (1 if header else 0)  # the non-blank lines after the header
    if done != n_rows and done:
        raise DataError(f"{path}: could not map the rows read to lines of the file ({done} rows, "
                        f"{n_rows} non-empty lines)")
    if not parts or not sum(map(len, parts)):
        raise DataError(f"{path}: no data rows")
    return pd.concat(parts, ignore_index=True)


def detect_layout(path: Path) -> str:
    """Return 'txt', 'csv' (the US DOT CSV, or the original columns with a header row) or 'partial' from the
    first non-empty line; raise ValueError naming the file otherwise."""
    with open_text(path) as fh:
        first = ""
        for line in fh:
            if line.strip():
                first = line.strip()
                break
    if not first:
        raise DataError(f"{path}: file is empty")
    if "," in first:
        header = [h.strip().strip('"').strip("'").strip().lower() for h in first.split(",")]
        if "vehicle_id" in header and "location" in header:
            return "csv"
        if "vehicle_id" in header and {"local_x(m)", "local_y(m)"} <= set(header):
            return "partial"
        if {c.lower() for c in REQUIRED} <= set(header):
            return "csv"  # the original columns with a header row (a common mirror): one site, named by the file
        if "vehicle_id" in header:
            missing = [c for c in REQUIRED if c.lower() not in header]
            raise DataError(f"{path}: CSV header lacks the column(s) {missing} of the NGSIM layouts (the US DOT "
                            f"CSV, or the original 18 columns with a header row). Header found: {first[:200]}")
        raise DataError(f"{path}: unknown layout: comma-separated but the first line is not an NGSIM header "
                         f"(no 'Vehicle_ID'): {first[:200]}")
    fields = first.split()
    if len(fields) == len(TXT_COLUMNS):
        try:
            [float(f) for f in fields]
        except ValueError:
            raise DataError(f"{path}: unknown layout: 18 whitespace-separated fields but not numeric: "
                             f"{first[:200]}") from None
        return "txt"
    raise DataError(f"{path}: unknown layout: first line has {len(fields)} whitespace-separated fields; the "
                     f"original NGSIM text layout has {len(TXT_COLUMNS)}, the US DOT CSV has a header row")


def _check_numeric(df: pd.DataFrame, cols: list[str], path: Path) -> None:
    """Raise a DataError naming file, line and column for any non-numeric or missing value."""
    for c in cols:
        col = df[c]
        if not pd.api.types.is_numeric_dtype(col):
            num = pd.to_numeric(col, errors="coerce")
            bad = num.isna() & col.notna()
            if bad.any():
                i = int(np.flatnonzero(bad.to_numpy())[0])
                raise DataError(f"{path}: line {df['_line'].iat[i]}: field {c} is not a number: {col.iloc[i]!r}")
            df[c] = num
            col = df[c]
        nan = col.isna().to_numpy()
        if nan.any():
            i = int(np.flatnonzero(nan)[0])
            raise DataError(f"{path}: line {df['_line'].iat[i]}: field {c} is empty or NaN "
                            f"({int(nan.sum())} such rows in this column)")
        v = col.to_numpy(dtype=float)
        if not np.isfinite(v).all():
            i = int(np.flatnonzero(~np.isfinite(v))[0])
            raise DataError(f"{path}: line {df['_line'].iat[i]}: field {c} is not finite: {col.iloc[i]!r}")


# Plausible ranges of the fields the reader uses, in the file's units (whole numbers where marked): a value
# outside is an error naming the line, never a wrapped integer, an inf or a kilometres-long jump downstream.
FT_RANGES = {  # column: (low, high, whole number)
    "Vehicle_ID": (0, 2**53, True), "Frame_ID": (0, 10**9, True), "Global_Time": (0, 10**14, True),
    "Local_X": (-1e5, 1e5, False), "Local_Y": (-1e5, 1e5, False),  # feet: +-30 km around the section
    "v_Length": (1.0, 200.0, False), "v_Width": (0.5, 50.0, False),  # feet
    # Lane_ID: freeways number lanes 1-8; the arterial sites of the US DOT CSV (Lankershim, Peachtree) use
    # codes for turn bays and intersections, so the bound only keeps the int16 lane column from wrapping
    "v_Class": (0, 20, True), "Lane_ID": (0, 1000, True),
}
MAX_FRAME_SPREAD = 864_000  # frames (24 h at 10 Hz) from the file's median frame: beyond is a typo


def _check_ranges(df: pd.DataFrame, ranges: dict, path: Path) -> None:
    for c, (lo, hi, whole) in ranges.items():
        if c not in df:
            continue
        v = df[c].to_numpy(float)
        bad = (v < lo) | (v > hi)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(f"{path}: line {df['_line'].iat[i]}: field {c} = {_num(v[i])} is outside "
                            f"{lo:g}..{hi:g} ({int(bad.sum())} such rows)")
        if whole:
            frac = v != np.round(v)
            if frac.any():
                i = int(np.flatnonzero(frac)[0])
                raise DataError(f"{path}: line {df['_line'].iat[i]}: field {c} = {_num(v[i])} is not a whole "
                                f"number ({int(frac.sum())} such rows)")


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e16 else f"{x:g}"


def _check_frame_spread(df: pd.DataFrame, path: Path) -> None:
    """Frames far from the rest of the file (a digit too many) would stretch a recording over days (one
    NGSIM file covers minutes; the US DOT CSV restarts frames per 15-minute period)."""
    f = df["Frame_ID"].to_numpy(np.int64)
    med = int(np.median(f))
    far = np.abs(f - med) > MAX_FRAME_SPREAD
    if far.any():
        i = int(np.flatnonzero(far)[0])
        raise DataError(f"{path}: line {df['_line'].iat[i]}: field Frame_ID = {f[i]} is more than "
                        f"{MAX_FRAME_SPREAD} frames (24 h) from the file's median frame {med}")


FRAME_MS = 100  # the NGSIM layouts' frames: 10 Hz, Global_Time in ms
MIN_MEDIAN_LENGTH_FT = 6.0  # a median vehicle under 6 ft long is a file in metres: cars 14-16 ft, motorcycles 7
ARTERIALS = ("lankershim", "peachtree")  # the US DOT CSV's arterial sites: two-way, with intersections


def _check_units_and_rate(df: pd.DataFrame, path: Path) -> None:
    """The two things the range checks cannot see: a file in metres (every value in range, all 3.3 times too
    small: speeds of 7 m/s, 1 m lanes) and a Global_Time that does not advance 100 ms per Frame_ID (0, in
    seconds, another rate), which would make every frame a recording of its own."""
    med = float(np.median(df["v_Length"].to_numpy(float)))
    if med < MIN_MEDIAN_LENGTH_FT:
        raise DataError(f"{path}: the vehicles' median v_Length is {med:g}, a car's length in metres, not feet; "
                        "the NGSIM layouts are in feet (Local_X, Local_Y, v_Length, v_Width): convert the file "
                        f"to feet (x / 0.3048) and prepare it again (a median under {MIN_MEDIAN_LENGTH_FT:g} ft "
                        "is refused)")
    f = df["Frame_ID"].to_numpy(np.int64)
    g = df["Global_Time"].to_numpy(np.int64)
    # a vehicle's rows in time order, one period at a time: the US DOT CSV restarts Frame_ID and the vehicle
    # ids every 15-minute period, so the same id's rows of two periods would interleave (minute bins of the
    # start time keep them apart, also where Global_Time is off: its start then drifts by minutes per hour)
    period = (g - FRAME_MS * f) // 60_000
    order = np.lexsort((f, df["Vehicle_ID"].to_numpy(), period, df["Location"].to_numpy()))
    v, loc, period, f, g = (a[order] for a in (df["Vehicle_ID"].to_numpy(), df["Location"].to_numpy(), period, f, g))
    same = (v[1:] == v[:-1]) & (loc[1:] == loc[:-1]) & (period[1:] == period[:-1]) & (f[1:] > f[:-1])
    if not same.any():
        return
    ms = float(np.median((g[1:] - g[:-1])[same] / (f[1:] - f[:-1])[same]))
    if abs(ms - FRAME_MS) > 1:
        rate = f" (a frame every {ms:g} ms: {1000 / ms:g} Hz)" if ms > 0 else ""
        raise DataError(f"{path}: field Global_Time advances {ms:g} ms per Frame_ID{rate} at the median of "
                        f"each vehicle's consecutive rows; the NGSIM layouts have {FRAME_MS} ms per frame (10 Hz, "
                        "Global_Time in ms since the epoch), from which a recording's start time is read")


def _read_txt(path: Path) -> pd.DataFrame:
    df = _table(path, header=False, sep=r"\s+", comment=None, names=TXT_COLUMNS, usecols=range(len(TXT_COLUMNS)),
                select=lambda chunk: chunk[REQUIRED + ["_line"]])  # the columns read, chunk by chunk
    _check_numeric(df, REQUIRED, path)
    _check_ranges(df, FT_RANGES, path)
    df["Location"] = _stem(path)
    _check_units_and_rate(df, path)
    start = df["Global_Time"].to_numpy(np.int64) - FRAME_MS * df["Frame_ID"].to_numpy(np.int64)
    df["recording"] = _recording_names(_stem(path), start)
    return df


def _read_csv(path: Path, location: str | None) -> pd.DataFrame:
    # header spellings differ between releases (v_length / v_Length ...): match case-insensitively
    canon = {c.lower(): c for c in TXT_COLUMNS + CSV_EXTRA}
    seen: set[str] = set()  # every Location of the file, for the message where --location matches none

    def select(chunk: pd.DataFrame) -> pd.DataFrame:
        """The columns read, and with ``location`` its rows only, of one chunk as it is parsed."""
        chunk.columns = [canon.get(str(c).strip().lower(), str(c).strip()) if c != "_line" else c
                         for c in chunk.columns]
        missing = [c for c in REQUIRED if c not in chunk.columns]
        if missing:
            raise DataError(f"{path}: missing column(s) {missing}; found {list(chunk.columns[:-1])}")
        if "Location" not in chunk.columns:  # the original columns with a header: one site, as a text file's
            chunk = chunk.assign(Location=_stem(path))
        chunk = chunk[REQUIRED + ["Location", "_line"]]
        loc = chunk["Location"]
        empty = loc.isna().to_numpy() | (loc.astype(str).str.strip() == "").to_numpy()
        if empty.any():
            i = int(np.flatnonzero(empty)[0])
            raise DataError(f"{path}: line {chunk['_line'].iat[i]}: field Location is empty "
                            f"({int(empty.sum())} such rows in its chunk of {CHUNK_ROWS:,} rows)")
        # one normalised name per distinct Location (a few), not a new string per row
        names, codes = np.unique(loc.astype(str).to_numpy(), return_inverse=True)
        names = np.array([n.strip().lower() for n in names], dtype=object)
        seen.update(names)
        if location is not None:
            keep = names[codes] == location.lower()
            chunk, codes = chunk[keep], codes[keep]
        return chunk.assign(Location=names[codes])

    try:
        df = _table(path, header=True, select=select)
    except DataError as exc:
        if location is None or not str(exc).endswith("no data rows") or not seen:
            raise
        raise DataError(f"{path}: no rows with Location == {location!r}; locations present: "
                        f"{sorted(seen)}") from None
    arterial = sorted(set(df["Location"].unique()) & set(ARTERIALS))
    if arterial:
        others = sorted(set(df["Location"].unique()) - set(ARTERIALS))
        raise DataError(f"{path}: Location {', '.join(arterial)}: an arterial site (traffic both ways along "
                        "Local_Y, intersections, turn bays), which the freeway readers cannot put in a road frame; "
                        + (f"give --location with one of the freeway sites {others}" if others
                           else "no freeway site (us-101, i-80) in the rows read"))
    _check_numeric(df, REQUIRED, path)
    _check_ranges(df, FT_RANGES, path)
    _check_units_and_rate(df, path)
    start = df["Global_Time"].to_numpy(np.int64) - FRAME_MS * df["Frame_ID"].to_numpy(np.int64)
    parts = []
    for loc, idx in df.groupby("Location").indices.items():
        parts.append(pd.Series(_recording_names(loc, start[idx]), index=idx))
    df["recording"] = pd.concat(parts).sort_index().to_numpy()
    return df


PARTIAL_SITE = "us-101-partial"
PARTIAL_LENGTH_M = 4.5  # the per-vehicle files carry no length: a typical car's (only the bumper offset uses it)
LANE_WIDTH_FT = 12.0
PARTIAL_MAX_LANE = 50  # lanes derived from local_x: beyond 50 x 12 ft from the left edge is no road


def _read_partial(path: Path) -> pd.DataFrame:
    """Per-vehicle rows in metres -> the columns of the feet layouts (so one conversion serves all three)."""
    df = _table(path, header=True)
    df.columns = [str(c).strip() for c in df.columns]
    cols = ["Vehicle_ID", "Frame_ID", "Global_Time", "local_x(m)", "local_y(m)"]
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; found {list(df.columns)}")
    _check_numeric(df, cols, path)
    _check_ranges(df, {**FT_RANGES, "local_x(m)": (-3e4, 3e4, False), "local_y(m)": (-3e4, 3e4, False)}, path)
    df["Local_X"] = df["local_x(m)"] / FEET
    df["Local_Y"] = df["local_y(m)"] / FEET
    df["v_Length"] = PARTIAL_LENGTH_M / FEET
    df["v_Width"] = 1.8 / FEET
    df["v_Class"] = 2
    df["Lane_ID"] = (np.floor(df["Local_X"] / LANE_WIDTH_FT) + 1).clip(lower=1).astype(np.int64)
    far = df["Lane_ID"].to_numpy() > PARTIAL_MAX_LANE
    if far.any():  # the lane follows from local_x: more than 50 lanes from the left edge is no road
        i = int(np.flatnonzero(far)[0])
        raise DataError(f"{path}: line {df['_line'].iat[i]}: field local_x(m) = {_num(df['local_x(m)'].iat[i])} "
                        f"puts the vehicle in lane {df['Lane_ID'].iat[i]} (12 ft lanes); at most "
                        f"{PARTIAL_MAX_LANE} ({int(far.sum())} such rows)")
    start = df["Global_Time"].to_numpy(np.int64) - 100 * df["Frame_ID"].to_numpy(np.int64)
    # every file names its recording by the original file's start time, so the vehicle files of one 15-minute
    # period are joined by load_tracks (one vehicle per file: no clashes; starts a jitter apart: Tracks.starts)
    df["recording"] = _recording_names(PARTIAL_SITE, start, always_dated=True)
    return df


def _recording_names(prefix: str, start_ms: np.ndarray, always_dated: bool = False) -> np.ndarray:
    """One recording per original file start time (Global_Time - 100 ms x Frame_ID, ms since the epoch),
    named by its earliest start; starts within ``START_TOLERANCE_MS`` of each other are one (a Global_Time
    written with a millisecond of jitter would otherwise deal one vehicle's rows into several recordings,
    each track rebuilt from a third of its points and the copies split apart as if they were other traffic).
    One recording is named ``prefix`` alone unless ``always_dated`` (files that are pieces of a recording)."""
    uniq, inv = np.unique(start_ms, return_inverse=True)
    group = np.concatenate([[0], np.cumsum(np.diff(uniq) > START_TOLERANCE_MS)])
    if group[-1] == 0 and not always_dated:
        return np.full(len(start_ms), prefix, dtype=object)
    first = uniq[np.r_[0, np.flatnonzero(np.diff(group)) + 1]]
    names = np.array([f"{prefix}@{u}" for u in first], dtype=object)
    return names[group[inv]]


def read_ngsim(path: str | Path, location: str | None = None) -> Tracks:
    """Read one NGSIM file of either layout into the road frame (metres, vehicle centres)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: file is empty")
    layout = detect_layout(path)
    if location is not None and layout != "csv":  # said, not ignored: the user meant to pick rows
        raise DataError(f"{path}: --location {location!r} selects rows of a US DOT CSV by its Location column; "
                        f"this is an NGSIM {'text' if layout == 'txt' else 'per-vehicle'} file, one site (named by "
                        "the file): give it without --location")
    raw = _read_csv(path, location) if layout == "csv" else {"txt": _read_txt, "partial": _read_partial}[layout](path)
    if raw.empty:
        raise DataError(f"{path}: no data rows")
    _check_frame_spread(raw, path)
    tf = ngsim_transform()
    length_m = raw["v_Length"].to_numpy(float) * FEET
    road = tf.source_to_road(raw[["Local_X", "Local_Y"]].to_numpy(float), length_m)
    df = pd.DataFrame({
        "recording": raw["recording"].to_numpy(),
        "vehicle_id": raw["Vehicle_ID"].to_numpy(np.int64),
        "frame": raw["Frame_ID"].to_numpy(np.int64),
        "lon": road[:, 0], "lat": road[:, 1],
        "lane": raw["Lane_ID"].to_numpy(np.int64),
        "length": length_m, "width": raw["v_Width"].to_numpy(float) * FEET,
        "vclass": raw["v_Class"].to_numpy(np.int64),
    })
    report = {"layout": layout, "rows_read": int(len(raw))}
    df = finalize_tracks(df, str(path), report)
    out_tf = partial_transform() if layout == "partial" else tf  # (the same road positions: feet x 0.3048 = m)
    transforms = {rec: out_tf for rec in df["recording"].unique()}
    # the site is the Location (US DOT CSV) or the file name (text files are one site each); recordings are
    # named "<site>" or "<site>@<start time>"
    sites = {rec: str(rec).split("@", 1)[0] for rec in transforms}
    # "<site>@<start ms>" (the site itself may hold an "@": a file named so)
    starts = {rec: int(tail) for rec in transforms if "@" in str(rec)
              and (tail := str(rec).rsplit("@", 1)[1]).isdigit()}
    return Tracks(df, transforms, source=f"ngsim-{layout}:{path}", report=report, sites=sites,
                  stitchable=layout == "partial", starts=starts)


def write_ngsim(tracks_df: pd.DataFrame, path: str | Path, layout: str = "txt", location: str = "us-101",
                start_ms: int = 1118846980000) -> None:
    """Write a tracks table (road frame) in an NGSIM layout, feet, front bumper (used by the simulator
    and by tests). Columns not known are written as 0."""
    path = Path(path)
    d = tracks_df
    n = len(d)
    tf = ngsim_transform()
    src = tf.road_to_source(d[["lon", "lat"]].to_numpy(float), d["length"].to_numpy(float))
    frame = d["frame"].to_numpy(np.int64)
    out = pd.DataFrame({
        "Vehicle_ID": d["vehicle_id"].to_numpy(np.int64), "Frame_ID": frame,
        "Total_Frames": d.groupby("vehicle_id")["frame"].transform("size").to_numpy(np.int64),
        "Global_Time": start_ms + 100 * frame,
        "Local_X": src[:, 0], "Local_Y": src[:, 1], "Global_X": np.zeros(n), "Global_Y": np.zeros(n),
        "v_Length": d["length"].to_numpy(float) / FEET, "v_Width": d["width"].to_numpy(float) / FEET,
        "v_Class": d["vclass"].to_numpy(np.int64),
        "v_Vel": d["speed"].to_numpy(float) / FEET if "speed" in d else np.zeros(n),
        "v_Acc": d["accel"].to_numpy(float) / FEET if "accel" in d else np.zeros(n),
        "Lane_ID": d["lane"].to_numpy(np.int64), "Preceding": np.zeros(n, np.int64),
        "Following": np.zeros(n, np.int64), "Space_Headway": np.zeros(n), "Time_Headway": np.zeros(n),
    })
    if layout == "txt":
        buf = io.StringIO()
        out.to_csv(buf, sep=" ", header=False, index=False, float_format="%.3f")
        path.write_text(buf.getvalue())
    elif layout == "csv":
        for c in CSV_EXTRA[:-1]:
            out[c] = 0
        out["Location"] = location
        out = out.rename(columns={"v_Length": "v_length"})  # the US DOT header spells it so
        out.to_csv(path, index=False, float_format="%.3f")
    else:
        raise ValueError(f"unknown NGSIM layout {layout!r}; use 'txt' or 'csv'")
