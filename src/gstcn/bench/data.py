"""`gstcn bench data`: rows per second of the NGSIM reader and of the whole preparation on a large file.

The large file is the given NGSIM file tiled into ``copies`` recordings of the US DOT CSV layout (vehicle
ids restart per copy, start times differ, as in the real multi-site CSV), so the benchmark exercises the
same code paths as the real 11-million-row NGSIM."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import pandas as pd

from ..data.ngsim import read_ngsim, write_ngsim


def bench_data(source: str | Path, copies: int = 10) -> dict:
    base = read_ngsim(source).df
    with tempfile.TemporaryDirectory(prefix="gstcn-bench-") as tmp:
        big = Path(tmp) / "big.csv"
        parts = []
        for k in range(copies):
            p = Path(tmp) / f"part{k}.csv"
            write_ngsim(base, p, layout="csv", start_ms=1118846980000 + k * 3_600_000)
            parts.append(pd.read_csv(p))
        pd.concat(parts, ignore_index=True).to_csv(big, index=False)
        rows = sum(len(p) for p in parts)
        t = time.perf_counter()
        tracks = read_ngsim(big)
        t_read = time.perf_counter() - t
        from ..data.prepare import prepare

        t = time.perf_counter()
        ds = prepare([big], Path(tmp) / "scenes.npz")
        t_prep = time.perf_counter() - t
    res = {"rows": rows, "recordings": len(tracks.recordings), "scenes": len(ds),
           "read_s": round(t_read, 2), "read_rows_per_s": round(rows / t_read),
           "prepare_s": round(t_prep, 2), "prepare_rows_per_s": round(rows / t_prep),
           "minutes_for_11M_rows": round(11e6 / (rows / t_prep) / 60, 2)}
    return res
