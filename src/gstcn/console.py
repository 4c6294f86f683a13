"""Small helpers for what the commands print: progress bars and a description of this machine."""
from __future__ import annotations

import platform
from pathlib import Path


def progress_bar(description: str):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(description), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeElapsedColumn(), TimeRemainingColumn(), transient=False)


def machine() -> dict:
    """Platform, Python, torch, CPU model, torch threads and the GPU where one is visible."""
    import torch

    info = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def busy_cores_hint() -> str | None:
    """A warning where this job's threads would share the cores with work already running: torch takes
    one thread per core by default, and two such jobs on the same cores each ran up to ten times slower
    than with their share (README, Performance: `gstcn bench evaluate` beside a training). None where the
    machine looks idle (1-minute load below 1), the job's threads fit beside the load, or OMP_NUM_THREADS
    is set (the user chose)."""
    import os

    import torch

    if "OMP_NUM_THREADS" in os.environ:
        return None
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):  # no load average on this platform
        return None
    cores, threads = os.cpu_count() or 1, torch.get_num_threads()
    if threads < 2 or load < 1.0 or load + threads <= cores + 0.5:
        return None
    return (f"warning: the machine is busy (1-minute load {load:.1f} on {cores} cores) and torch will use "
            f"{threads} threads: beside another job that can make this one several times slower; give each "
            f"job its share, e.g. OMP_NUM_THREADS={max(1, cores - round(load))} (README, Performance)")
