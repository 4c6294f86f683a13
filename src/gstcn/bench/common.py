"""What every benchmark shares: timing of calls, the extra peak memory of a call, writing results."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..evaluation.tables import write_json


def _reset_peak_rss() -> bool:
    """Give freed heap memory back to the OS (glibc keeps it otherwise, hiding the next call's peak), then
    reset the kernel's peak-RSS counter (VmHWM)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _rss_kb(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_memory_mb(fn, inputs, device: str) -> float | None:
    """Extra memory one call needs at its peak (MB)."""
    with torch.no_grad():
        if device == "cuda":
            torch.cuda.synchronize()
            base = torch.cuda.memory_allocated()
            torch.cuda.reset_peak_memory_stats()
            fn(*inputs)
            torch.cuda.synchronize()
            return (torch.cuda.max_memory_allocated() - base) / 2 ** 20
        if not _reset_peak_rss():
            return None
        base = _rss_kb("VmRSS")
        fn(*inputs)
        peak = _rss_kb("VmHWM")
        return None if base is None or peak is None else max(0.0, (peak - base) / 1024)


def time_calls(fn, inputs, repeats: int, warmup: int, device: str) -> dict:
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    with torch.no_grad():
        for _ in range(warmup):
            fn(*inputs)
        sync()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn(*inputs)
            sync()
            ts.append(time.perf_counter() - t)
    ts = np.asarray(ts) * 1e3
    return {"median_ms": float(np.median(ts)), "p25_ms": float(np.percentile(ts, 25)),
            "p75_ms": float(np.percentile(ts, 75)), "min_ms": float(ts.min()), "repeats": len(ts)}


def write_results(res: dict, out: str | None) -> None:
    if out:
        print(f"wrote {write_json(out, res)}")
