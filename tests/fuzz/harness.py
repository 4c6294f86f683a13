"""Seeded mutation fuzzer for the readers and ``prepare`` (issue: no crash, hang or silent garbage).

Every case takes one seed file (real NGSIM US-101 rows and CommonRoad scenes from ../shared/data where they
exist, simulated freeway traffic always), applies 1-3 random mutations (cell values such as NaN / inf /
1e300 / 40000 / fractions / text, ragged or missing fields, deleted / duplicated / shuffled lines, teleports,
far frame numbers, truncation, byte flips, BOM, gzip, CRLF, non-UTF-8 bytes; for CommonRoad XML: numbers
of any element replaced, elements removed, ids clashed, the time step changed, truncation) and runs
``gstcn.data.prepare.prepare`` on it, writing the dataset. Outcomes:

  ok        prepare wrote a dataset, and the dataset passes the independent checks below
  error     the package's own DataError, whose message names the file
  unnamed   a DataError that does not name the file               (failure)
  crash     any other exception                                      (failure)
  hang      longer than the watchdog's limit (default 60 s)          (failure)
  memory    MemoryError under the per-worker address-space limit     (failure)
  garbage   a written dataset with non-finite or out-of-range values (failure)

Output checks on every written dataset (independent of the package's own validation): positions finite and
within 1e6 m where observed, lanes 0..1000, vehicle lengths finite in (0, 100] m, member and centre indices
in range, and no step between consecutive observed 5 Hz samples of a track faster than 100 m/s.

Run: ``python tests/fuzz/harness.py --cases 10000 --workers 2 --report runs/fuzz.json``; the suite runs a
seeded subset (tests/fuzz/test_fuzz.py).
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import random
import resource
import signal
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
FAILURES = ("unnamed", "crash", "hang", "memory", "garbage", "died")

MAX_POS_M = 1e6
MAX_LANE = 1000  # the readers' bound (NGSIM arterial lane codes); int16 wraps at 32767
MAX_SPEED = 100.0  # m/s between consecutive 5 Hz samples: no road vehicle; a teleport kept as motion

VALUES = ["nan", "NaN", "inf", "-inf", "", " ", "abc", "1e300", "-1e300", "1e308", "1e309", "-5", "0", "-1",
          "0.5", "3.7", "40000", "1e9", "1e20", "-1e9", "9223372036854775808", "0x10", "1,5", '"7"', "\u00e9",
          "None", "1e-300"]


# ----------------------------------------------------------------------------------------------- seeds
@dataclass
class Seed:
    name: str
    kind: str  # ngsim-txt | ngsim-csv | ngsim-partial | commonroad
    suffix: str
    data: bytes
    options: dict = field(default_factory=dict)


def _sim_tracks(seed: int):
    sys.path.insert(0, str(HERE.parent))
    from conftest import weaving_tracks  # the suite's simulated traffic (varying speeds, lateral drift)

    return weaving_tracks(seconds=12.0, n_lanes=3, per_lane=4, seed=seed)


def _ngsim_bytes(df, layout: str) -> bytes:
    from gstcn.data.ngsim import write_ngsim

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"x.{layout}"
        write_ngsim(df, p, layout=layout)
        return p.read_bytes()


def _trim_commonroad(path: Path, keep: int) -> bytes:
    """The scenario with only its ``keep`` longest-tracked dynamic obstacles (fast cases, same structure)."""
    root = ET.parse(path).getroot()
    obs = sorted((e for e in root if e.tag == "dynamicObstacle"), key=lambda e: -len(list(e.iter("state"))))
    for e in obs[keep:]:
        root.remove(e)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def build_seeds() -> list[Seed]:
    seeds = []
    sim = _sim_tracks(0)
    seeds.append(Seed("sim.txt", "ngsim-txt", ".txt", _ngsim_bytes(sim, "txt")))
    seeds.append(Seed("sim.csv", "ngsim-csv", ".csv", _ngsim_bytes(sim, "csv")))
    us101 = SHARED_DATA / "ngsim-us101-commonroad" / "USA_US101-10_1_T-1.xml"
    if us101.exists():
        from gstcn.data.commonroad import read_commonroad

        real = read_commonroad(us101).df
        real = real[real["vehicle_id"].isin(sorted(real["vehicle_id"].unique())[:25])]
        seeds.append(Seed("us101-real.txt", "ngsim-txt", ".txt", _ngsim_bytes(real, "txt")))
        seeds.append(Seed("us101-real.csv", "ngsim-csv", ".csv", _ngsim_bytes(real, "csv")))
        seeds.append(Seed("us101-real.xml", "commonroad", ".xml", _trim_commonroad(us101, 12)))
    partial = sorted((SHARED_DATA / "ngsim-us101-partial").glob("*.csv"))[:2]
    if partial:
        lines = []
        for i, f in enumerate(partial):
            rows = f.read_text().splitlines()
            lines += (rows[:1] if i == 0 else []) + rows[1:120]
        seeds.append(Seed("partial-real.csv", "ngsim-partial", ".csv", ("\n".join(lines) + "\n").encode()))
    mona = sorted((SHARED_DATA / "mona-munich-commonroad" / "east").glob("*.xml"))
    if mona:
        seeds.append(Seed("mona-real.xml", "commonroad", ".xml", _trim_commonroad(mona[0], 12)))
    return seeds


# ------------------------------------------------------------------------------------------- mutations
def _lines(data: bytes) -> list[str]:
    return data.decode("utf-8", errors="replace").splitlines()


def _join(lines: list[str]) -> bytes:
    return ("\n".join(lines) + "\n").encode("utf-8", errors="surrogateescape")


def _split(line: str, sep: str | None) -> list[str]:
    return line.split(sep) if sep else line.split()


def _unsplit(fields: list[str], sep: str | None) -> str:
    return (sep or " ").join(fields)


class TableMutator:
    """Mutations of a delimited table (NGSIM text or CSV); ``header`` is 1 where the first line names columns."""

    def __init__(self, seed: Seed):
        self.sep = None if seed.kind == "ngsim-txt" else ","
        self.header = 0 if seed.kind == "ngsim-txt" else 1

    def _row(self, rng, lines):
        return rng.randrange(self.header, len(lines)) if len(lines) > self.header else None

    def cell(self, rng, lines):
        i = self._row(rng, lines)
        if i is None:
            return "cell(no rows)"
        f = _split(lines[i], self.sep)
        j = rng.randrange(len(f))
        v = rng.choice(VALUES) if rng.random() < 0.7 else _scaled(rng, f[j])
        f[j] = v
        lines[i] = _unsplit(f, self.sep)
        return f"cell(line {i + 1}, field {j}, {v!r})"

    def column(self, rng, lines):
        """One value in every row of a column (a unit error, a constant, an empty column)."""
        if len(lines) <= self.header:
            return "column(no rows)"
        j = rng.randrange(len(_split(lines[self.header], self.sep)))
        v = rng.choice(VALUES + ["scale"])
        for i in range(self.header, len(lines)):
            f = _split(lines[i], self.sep)
            if j < len(f):
                f[j] = _scaled(rng, f[j]) if v == "scale" else v
                lines[i] = _unsplit(f, self.sep)
        return f"column({j}, {v!r})"

    def ragged(self, rng, lines):
        i = self._row(rng, lines)
        if i is None:
            return "ragged(no rows)"
        f = _split(lines[i], self.sep)
        if rng.random() < 0.5 and len(f) > 1:
            del f[rng.randrange(len(f)) if rng.random() < 0.5 else -1]
            what = "field removed"
        else:
            f.insert(rng.randrange(len(f) + 1), rng.choice(["1", "", "x"]))
            what = "field added"
        lines[i] = _unsplit(f, self.sep)
        return f"ragged(line {i + 1}, {what})"

    def lines_op(self, rng, lines):
        op = rng.choice(["delete", "duplicate", "swap", "blank", "spaces", "garbage", "header-only", "one-row",
                         "reverse", "delete-many"])
        i = self._row(rng, lines)
        if i is None:
            return f"lines({op}: no rows)"
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            k = self._row(rng, lines)
            lines[i], lines[k] = lines[k], lines[i]
        elif op == "blank":
            lines.insert(i, "")
        elif op == "spaces":
            lines.insert(i, "   \t ")
        elif op == "garbage":
            lines.insert(i, rng.choice(["#comment", "<html>", "1 2 3", ",,,,", "\x00\x01", "Vehicle_ID,Frame_ID"]))
        elif op == "header-only":
            del lines[self.header:]
        elif op == "one-row":
            del lines[self.header + 1:]
        elif op == "reverse":
            lines[self.header:] = lines[self.header:][::-1]
        elif op == "delete-many":
            k = rng.randrange(i, len(lines) + 1)
            del lines[i:k]
        return f"lines({op} at {i + 1})"

    def vehicle(self, rng, lines):
        """Structural edits of one vehicle's rows: a teleport, far or odd frame numbers, another id."""
        if len(lines) <= self.header:
            return "vehicle(no rows)"
        cols = self._columns(lines)
        rows = [i for i in range(self.header, len(lines))]
        vid_col = cols.get("vehicle_id", 0)
        target = _split(lines[rng.choice(rows)], self.sep)
        if vid_col >= len(target):
            return "vehicle(short row)"
        vid = target[vid_col]
        mine = [i for i in rows if (f := _split(lines[i], self.sep)) and len(f) > vid_col and f[vid_col] == vid]
        op = rng.choice(["teleport", "far-frame", "odd-frames", "frame-shift", "id-clash", "reverse-time", "sidestep"])
        frame_col, y_col, x_col = cols.get("frame_id", 1), cols.get("y", 5), cols.get("x", 4)
        cut = rng.randrange(len(mine))
        for n, i in enumerate(mine):
            f = _split(lines[i], self.sep)
            if max(frame_col, y_col) >= len(f):
                continue
            try:
                if op == "teleport" and n >= cut:
                    f[y_col] = repr(float(f[y_col]) + rng.choice([1000.0, -1000.0, 300.0]))
                elif op == "far-frame" and n == cut:
                    f[frame_col] = str(int(float(f[frame_col])) + rng.choice([10**9, 10**8, -10**9, 10**6]))
                elif op == "odd-frames":
                    f[frame_col] = str(2 * int(float(f[frame_col])) + 1)
                elif op == "frame-shift" and n >= cut:
                    f[frame_col] = str(int(float(f[frame_col])) + rng.choice([1, 3, 50]))
                elif op == "id-clash":
                    f[vid_col] = _split(lines[rows[0]], self.sep)[vid_col]
                elif op == "reverse-time":
                    f[frame_col] = str(-int(float(f[frame_col])))
                elif op == "sidestep" and x_col < len(f):  # the whole vehicle far to the side of the road
                    f[x_col] = repr(float(f[x_col]) + rng.choice([500.0, 2000.0, -300.0]))
            except (ValueError, OverflowError):
                continue
            lines[i] = _unsplit(f, self.sep)
        return f"vehicle({op}, id {vid})"

    def header_op(self, rng, lines):
        if not self.header or not lines:
            return "header(none)"
        f = lines[0].split(",")
        op = rng.choice(["quote", "drop", "rename", "shuffle", "case", "spaces"])
        j = rng.randrange(len(f))
        if op == "quote":
            f = [f'"{c}"' for c in f]
        elif op == "drop":
            for i in range(len(lines)):
                g = lines[i].split(",")
                if j < len(g):
                    del g[j]
                lines[i] = ",".join(g)
            return f"header(drop column {j})"
        elif op == "rename":
            f[j] = f[j] + "_x"
        elif op == "shuffle":
            rng.shuffle(f)
        elif op == "case":
            f = [c.upper() for c in f]
        elif op == "spaces":
            f = [f" {c} " for c in f]
        lines[0] = ",".join(f)
        return f"header({op})"

    def _columns(self, lines) -> dict:
        if not self.header:
            return {"vehicle_id": 0, "frame_id": 1, "x": 4, "y": 5}
        names = [c.strip().strip('"').lower() for c in lines[0].split(",")]
        out = {}
        wanted = {"vehicle_id": ("vehicle_id",), "frame_id": ("frame_id",), "x": ("local_x", "local_x(m)"),
                  "y": ("local_y", "local_y(m)")}
        for key, cands in wanted.items():
            for c in cands:
                if c in names:
                    out[key] = names.index(c)
        return out

    OPS = ("cell", "cell", "cell", "column", "ragged", "lines_op", "vehicle", "vehicle", "header_op")

    def mutate(self, rng, data: bytes) -> tuple[bytes, list[str]]:
        lines = _lines(data)
        done = [getattr(self, rng.choice(self.OPS))(rng, lines) for _ in range(rng.randint(1, 3))]
        return _join(lines), done


def _scaled(rng, text: str) -> str:
    try:
        x = float(text)
    except ValueError:
        return text
    return repr(x * rng.choice([1e3, 1e6, -1.0, 0.0, 0.5, 1e-6]) + rng.choice([0.0, 0.5, 1000.0]))


class XmlMutator:
    """Mutations of a CommonRoad scenario, on the element tree (numbers, structure, ids, time step)."""

    NUMERIC_TAGS = ("x", "y", "exact", "intervalStart", "intervalEnd", "length", "width")

    def mutate(self, rng, data: bytes) -> tuple[bytes, list[str]]:
        root = ET.fromstring(data)
        done = [self._one(rng, root) for _ in range(rng.randint(1, 3))]
        return ET.tostring(root, encoding="utf-8", xml_declaration=True), done

    def _one(self, rng, root) -> str:
        op = rng.choice(["number", "number", "number", "obstacle-number", "remove", "obstacle", "time-step",
                         "lanelet"])
        if op == "number":
            els = [e for e in root.iter() if e.tag in self.NUMERIC_TAGS]
            e = rng.choice(els)
            e.text = rng.choice(VALUES) if rng.random() < 0.7 else _scaled(rng, e.text or "")
            return f"number({e.tag}={e.text!r})"
        if op == "obstacle-number":  # a number inside a vehicle's states (positions, orientation, time)
            obs = [o for o in root if o.tag == "dynamicObstacle"]
            if not obs:
                return "obstacle-number(none)"
            o = rng.choice(obs)
            parent = rng.choice(["position", "orientation", "time", "velocity", "shape"])
            els = [e for p in o.iter(parent) for e in p.iter() if e.tag in self.NUMERIC_TAGS]
            if not els:
                return f"obstacle-number({parent}: none)"
            e = rng.choice(els)
            e.text = rng.choice(VALUES + ["1e20", "-1e20"])
            return f"obstacle-number({o.get('id')}/{parent}/{e.tag}={e.text!r})"
        if op == "remove":
            parents = [(p, c) for p in root.iter() for c in p
                       if c.tag in ("position", "orientation", "time", "shape", "state", "initialState",
                                    "trajectory", "leftBound", "rightBound", "point", "velocity", "type")]
            p, c = rng.choice(parents)
            p.remove(c)
            return f"remove({p.tag}/{c.tag})"
        if op == "obstacle":
            obs = [o for o in root if o.tag == "dynamicObstacle"]
            if not obs:
                return "obstacle(none)"
            o = rng.choice(obs)
            what = rng.choice(["id-clash", "id-negative", "id-text", "duplicate", "remove-all", "type"])
            if what == "id-clash":
                o.set("id", obs[0].get("id"))
            elif what == "id-negative":
                o.set("id", "-7")
            elif what == "id-text":
                o.set("id", "abc")
            elif what == "duplicate":
                root.append(ET.fromstring(ET.tostring(o)))
            elif what == "remove-all":
                for x in obs:
                    root.remove(x)
            elif what == "type":
                for t in o.iter("type"):
                    t.text = rng.choice(["unknown", "", "truck", "bicycle", "xyz"])
            return f"obstacle({what}, {o.get('id')})"
        if op == "time-step":
            v = rng.choice(["0", "-0.1", "nan", "inf", "1e9", "0.04", "0.3", "0.7", "abc", "1e-9"])
            root.set("timeStepSize", v)
            return f"time-step({v})"
        lls = [e for e in root if e.tag == "lanelet"]
        if not lls:
            return "lanelet(none)"
        ll = rng.choice(lls)
        what = rng.choice(["remove", "remove-all", "adjacent-missing", "reverse-bound", "one-point"])
        if what == "remove":
            root.remove(ll)
        elif what == "remove-all":
            for x in lls:
                root.remove(x)
        elif what == "adjacent-missing":
            for a in ll.iter("adjacentLeft"):
                a.set("ref", "999999")
        elif what == "reverse-bound":
            for b in ll.iter("leftBound"):
                pts = list(b.iter("point"))
                for p in pts:
                    b.remove(p)
                for p in reversed(pts):
                    b.append(p)
        elif what == "one-point":
            for b in list(ll.iter("leftBound")) + list(ll.iter("rightBound")):
                for p in list(b.iter("point"))[1:]:
                    b.remove(p)
        return f"lanelet({what}, {ll.get('id')})"


def _bytes_op(rng, data: bytes) -> tuple[bytes, str]:
    """Whole-file edits any format can meet (encodings, truncation, corruption)."""
    op = rng.choice(["bom", "crlf", "latin1", "truncate", "flip", "gzip", "empty", "nul"])
    if op == "bom":
        return b"\xef\xbb\xbf" + data, op
    if op == "crlf":
        return data.replace(b"\n", b"\r\n"), op
    if op == "latin1":
        i = rng.randrange(len(data)) if data else 0
        return data[:i] + b"\xe9\xff" + data[i:], f"latin1 at {i}"
    if op == "truncate":
        i = rng.randrange(len(data)) if data else 0
        return data[:i], f"truncate at {i}"
    if op == "flip":
        b = bytearray(data)
        for _ in range(rng.randint(1, 5)):
            if b:
                b[rng.randrange(len(b))] = rng.randrange(256)
        return bytes(b), "flip"
    if op == "gzip":
        return gzip.compress(data, mtime=0), op
    if op == "nul":
        return data.replace(b",", b"\x00", 1), op
    return b"", op


def make_case(seeds: list[Seed], index: int, base_seed: int = 0) -> dict:
    """Case ``index`` of run ``base_seed``: the mutated bytes, the file suffix, options, what was done."""
    rng = random.Random(f"{base_seed}:{index}")
    seed = seeds[index % len(seeds)]
    data, done = seed.data, []
    if seed.kind == "commonroad":
        if rng.random() < 0.85:
            data, done = XmlMutator().mutate(rng, data)
    elif rng.random() < 0.9:
        data, done = TableMutator(seed).mutate(rng, data)
    suffix = seed.suffix
    if rng.random() < 0.15:
        data, op = _bytes_op(rng, data)
        done.append(op)
        if op == "gzip":
            suffix += ".gz"
    options = {}
    if seed.kind == "ngsim-csv" and rng.random() < 0.3:
        options["location"] = rng.choice(["us-101", "i-80", "", "US-101"])
    if seed.kind == "commonroad" and rng.random() < 0.3:
        options["road_frame"] = "rigid"
    if rng.random() < 0.15:
        options["clean"] = False
    return {"index": index, "seed": seed.name, "suffix": suffix, "data": data, "mutations": done,
            "options": options}


# -------------------------------------------------------------------------------------- running a case
class Hang(BaseException):
    """Raised by the watchdog; a BaseException so that no ``except Exception`` of the code under test eats it."""


def _alarm(signum, frame):
    raise Hang()


def check_dataset(path: Path) -> list[str]:
    """Independent checks of a written dataset (module docstring); returns the problems found."""
    import numpy as np

    z = np.load(path, allow_pickle=False)
    out = []
    pos, valid, lane = z["pos"], z["valid"].astype(bool), z["lane"]
    if not np.isfinite(pos[valid]).all():
        out.append("non-finite position of an observed sample")
    elif len(pos[valid]) and np.abs(pos[valid]).max() > MAX_POS_M:
        out.append(f"position beyond {MAX_POS_M:g} m")
    if len(lane) and (lane.min() < 0 or lane.max() > MAX_LANE):
        out.append(f"lane out of 0..{MAX_LANE}: {lane.min()}..{lane.max()}")
    length = z["trk_length"]
    if not (np.isfinite(length).all() and (length > 0).all() and (length <= 100).all()):
        out.append("vehicle length not in (0, 100] m")
    n, off, members, centre = z["sc_n"], z["sc_off"], z["members"], z["sc_centre"]
    if len(n) == 0 or (centre < 0).any() or (centre >= n).any() or (off + n > len(members)).any():
        out.append("scene index out of range")
    if len(members) and (members.min() < 0 or members.max() >= len(z["trk_len"])):
        out.append("member index out of range")
    trk_len, trk_off = z["trk_len"], z["trk_off"]
    same = np.ones(len(pos) - 1, bool) if len(pos) else np.zeros(0, bool)
    ends = (trk_off + trk_len - 1)[:-1]
    same[ends[ends < len(same)]] = False
    both = same & valid[:-1] & valid[1:]
    if both.any():
        speed = np.linalg.norm(np.diff(pos, axis=0)[both], axis=1) * 5.0  # 5 Hz samples
        if speed.max() > MAX_SPEED:
            out.append(f"a {speed.max():.0f} m/s step between consecutive samples of a track")
    return out


def run_case(case: dict, workdir: str, timeout: float) -> dict:
    """Run prepare on one case under the watchdog; classify the outcome (module docstring)."""
    from gstcn.data.prepare import prepare
    from gstcn.errors import DataError

    path = Path(workdir) / f"case{case['index']}{case['suffix']}"
    path.write_bytes(case["data"])
    out = path.with_suffix(".npz")
    opts = dict(case["options"])
    kw = {k: opts[k] for k in ("location", "road_frame", "clean") if k in opts}
    res = {k: case[k] for k in ("index", "seed", "mutations", "options")}
    t = time.perf_counter()
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        prepare([path], out=out, **kw)
        signal.setitimer(signal.ITIMER_REAL, 0)
        problems = check_dataset(out)
        res.update(outcome="garbage" if problems else "ok", message="; ".join(problems))
    except Hang:
        res.update(outcome="hang", message=f"no result after {timeout:g} s")
    except MemoryError:
        signal.setitimer(signal.ITIMER_REAL, 0)
        res.update(outcome="memory", message="MemoryError")
    except DataError as exc:
        signal.setitimer(signal.ITIMER_REAL, 0)
        msg = str(exc)
        res.update(outcome="error" if str(path) in msg or path.name in msg else "unnamed", message=msg[:300])
    except Exception as exc:
        signal.setitimer(signal.ITIMER_REAL, 0)
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        res.update(outcome="crash", message=f"{type(exc).__name__}: {str(exc)[:200]} "
                                            f"({Path(tb.filename).name}:{tb.lineno})")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        for p in (path, out):
            p.unlink(missing_ok=True)
    res["seconds"] = round(time.perf_counter() - t, 3)
    res["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return res


_SEEDS: list[Seed] = []
_WORKDIR = ""


def _init_worker(memory_mb: int, seeds: list[Seed], workdir: str) -> None:
    global _SEEDS, _WORKDIR
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    resource.setrlimit(resource.RLIMIT_AS, (memory_mb << 20, memory_mb << 20))
    _SEEDS, _WORKDIR = seeds, workdir
    sys.stdout = open(os.devnull, "w")  # commonroad-io prints format notes for every file
    import logging
    import warnings

    logging.disable(logging.WARNING)
    warnings.simplefilter("ignore")


def _work(args) -> dict:
    index, base_seed, timeout = args
    return run_case(make_case(_SEEDS, index, base_seed), _WORKDIR, timeout)


def run(cases: int, base_seed: int = 0, workers: int = 2, timeout: float = 60.0, memory_mb: int = 4096,
        start: int = 0, progress=None) -> dict:
    """Run cases ``start .. start + cases - 1`` and return counts and the failures."""
    seeds = build_seeds()
    t = time.perf_counter()
    results: list[dict] = []
    todo = list(range(start, start + cases))
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the workers
    def died(i):
        return {"index": i, "outcome": "died", "message": "worker process died",
                **{k: v for k, v in make_case(seeds, i, base_seed).items() if k in ("seed", "mutations", "options")}}

    def pool(n):
        return ProcessPoolExecutor(n, initializer=_init_worker, initargs=(memory_mb, seeds, workdir))

    def record(r):
        results.append(r)
        todo.remove(r["index"])
        if progress:
            progress(len(results), r)

    with tempfile.TemporaryDirectory(prefix="gstcn-fuzz-") as workdir:
        try:
            with pool(workers) as p:
                futs = {i: p.submit(_work, (i, base_seed, timeout)) for i in todo}
                for f in futs.values():
                    record(f.result())
        except BrokenProcessPool:
            # a worker died (killed, segfault) and took the pool down: which case did it is unknown, so the
            # unfinished ones run one per fresh process, and only a case whose own process dies fails
            for i in list(todo):
                try:
                    with pool(1) as p:
                        record(p.submit(_work, (i, base_seed, timeout)).result())
                except BrokenProcessPool:
                    record(died(i))
    counts = collections.Counter(r["outcome"] for r in results)
    by_seed = collections.defaultdict(collections.Counter)
    for r in results:
        by_seed[r["seed"]][r["outcome"]] += 1
    fails = sorted((r for r in results if r["outcome"] in FAILURES), key=lambda r: r["index"])
    return {"cases": len(results), "base_seed": base_seed, "seeds": [s.name for s in seeds],
            "seed_kinds": {s.name: s.kind for s in seeds}, "counts": dict(counts),
            "by_seed": {k: dict(v) for k, v in by_seed.items()}, "failures": fails,
            "max_seconds": max((r.get("seconds", 0) for r in results), default=0),
            "peak_rss_mb": max((r.get("peak_rss_mb", 0) for r in results), default=0),
            "wall_s": round(time.perf_counter() - t, 1), "timeout_s": timeout, "memory_limit_mb": memory_mb}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--timeout", type=float, default=60.0, help="watchdog per case, seconds")
    p.add_argument("--memory-mb", type=int, default=4096, help="address-space limit per worker")
    p.add_argument("--report", default=None, help="write the counts and failures as JSON here")
    a = p.parse_args(argv)

    def progress(k, r):
        if k % 500 == 0 or r["outcome"] in FAILURES:
            print(f"[{k}/{a.cases}] case {r['index']} {r['outcome']} {r.get('message', '')[:150]}", flush=True)

    rep = run(a.cases, a.seed, a.workers, a.timeout, a.memory_mb, a.start, progress)
    summary = {k: v for k, v in rep.items() if k != "failures"}
    print(json.dumps(summary, indent=1))
    for r in rep["failures"][:50]:
        print(f"FAIL case {r['index']} ({r['seed']}, {r['mutations']}, {r['options']}): {r['outcome']}: "
              f"{r.get('message', '')}")
    if a.report:
        Path(a.report).parent.mkdir(parents=True, exist_ok=True)
        Path(a.report).write_text(json.dumps(rep, indent=1, default=str))
    return 1 if rep["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
