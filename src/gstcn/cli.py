"""`gstcn <verb>`: thin argument parsing over library functions (which the tests call too)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _progress_bar(description: str):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(description), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeElapsedColumn(), TimeRemainingColumn(), transient=False)


def cmd_simulate(a) -> int:
    from .data.simulate import SimConfig, simulate

    cfg = SimConfig(minutes=a.minutes, warmup_minutes=a.warmup, seed=a.seed)
    with _progress_bar("simulating (SUMO)") as bar:
        task = bar.add_task("sim", total=1.0)
        info = simulate(a.out, cfg, progress=lambda s, e: bar.update(task, completed=min(s / e, 1.0)))
        bar.update(task, completed=1.0)
    print(json.dumps(info, indent=2))
    return 0


def _scene_cfg(a):
    from .data.scenes import SceneConfig

    return SceneConfig(hist_seconds=a.history, fut_seconds=a.future, stride_seconds=a.stride,
                       lon_range=a.range, adjacent_lanes=a.adjacent_lanes, order=a.order)


def cmd_prepare(a) -> int:
    from .data.clean import CleanConfig
    from .data.prepare import prepare, summarize
    from .data.scenes import SplitConfig

    split = SplitConfig(method=a.split, fractions=tuple(a.fractions), block_seconds=a.block, seed=a.seed)
    clean = CleanConfig(max_speed=a.max_speed, max_accel=a.max_accel, max_gap=a.max_gap)
    ds = prepare(a.inputs, a.out, _scene_cfg(a), split, clean, location=a.location, clean=not a.no_clean,
                 log=lambda m: print(m, file=sys.stderr))
    _print_summary(summarize(ds))
    return 0


def _print_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"prepared dataset: {s['source']}")
    t.add_column("what")
    t.add_column("value", justify="right")
    vps = s["vehicles_per_scene"]
    rows = [("recordings", s["recordings"]), ("vehicles", s["vehicles"]), ("5 Hz samples", s["samples_5hz"]),
            ("scenes (windows)", s["scenes"]),
            ("vehicles per scene (mean / min / median / max)",
             f"{vps['mean']:.1f} / {vps['min']} / {vps['median']:.0f} / {vps['max']}"),
            (f"windows per split ({s['split_method']})",
             " / ".join(f"{k} {v}" for k, v in s["windows_per_split"].items())),
            ("speed m/s (mean, p5, p95)",
             f"{s['speed_mps']['mean']:.1f}, {s['speed_mps']['p5']:.1f}, {s['speed_mps']['p95']:.1f}"),
            ("lane changes (vehicles changing lane)", f"{s['lane_changes']} ({s['vehicles_changing_lane']})"),
            ("history / future points at Hz", f"{s['history_points']} / {s['future_points']} at {s['hz']}")]
    for k, v in s["preprocessing"].items():
        rows.append((f"preprocessing: {k}", v))
    for k, v in rows:
        t.add_row(str(k), str(v))
    Console().print(t)


def cmd_summary(a) -> int:
    from .data.prepare import summarize
    from .data.scenes import SceneDataset

    s = summarize(SceneDataset.load(a.data))
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        _print_summary(s)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gstcn", description="GSTCN vehicle trajectory prediction")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("simulate", help="generate freeway traffic with SUMO, written as an NGSIM text file")
    s.add_argument("--minutes", type=float, default=5.0, help="recorded minutes (after the warm-up)")
    s.add_argument("--warmup", type=float, default=3.0, help="warm-up minutes, not recorded")
    s.add_argument("--seed", type=int, default=0, help="SUMO random seed (same seed, same file)")
    s.add_argument("--out", required=True, help="output file (NGSIM original text layout)")
    s.set_defaults(fn=cmd_simulate)

    s = sub.add_parser("prepare", help="NGSIM / CommonRoad / simulated files -> cached training scenes")
    s.add_argument("inputs", nargs="+", help="files or folders: NGSIM .txt/.csv, CommonRoad .xml")
    s.add_argument("--out", required=True, help="output .npz")
    s.add_argument("--location", help="NGSIM US DOT CSV: keep only this Location (e.g. us-101, i-80)")
    add_scene_args(s)
    s.add_argument("--split", choices=["time", "vehicle", "random"], default="time",
                   help="time blocks (no leakage, default), centre vehicle id, or random windows (the paper)")
    s.add_argument("--fractions", type=float, nargs=3, default=[0.7, 0.1, 0.2], help="train val test")
    s.add_argument("--block", type=float, default=60.0, help="time-block length in s for --split time")
    s.add_argument("--seed", type=int, default=0, help="split seed")
    s.add_argument("--no-clean", action="store_true", help="skip implausible-point removal and PCHIP filling")
    s.add_argument("--max-speed", type=float, default=50.0, help="m/s, jump detection")
    s.add_argument("--max-accel", type=float, default=30.0, help="m/s^2, spike detection at 10 Hz")
    s.add_argument("--max-gap", type=float, default=1.0, help="s, longest gap filled by PCHIP")
    s.set_defaults(fn=cmd_prepare)

    s = sub.add_parser("summary", help="print what a prepared dataset holds")
    s.add_argument("data", help="prepared .npz")
    s.add_argument("--json", action="store_true", help="JSON instead of a table")
    s.set_defaults(fn=cmd_summary)

    try:
        from .commands import register  # model / training / evaluation verbs
    except ImportError:  # pragma: no cover - while building the package up
        register = None
    if register:
        register(sub)
    return p


def add_scene_args(s) -> None:
    s.add_argument("--history", type=float, default=3.0, help="history seconds (plus the current point)")
    s.add_argument("--future", type=float, default=5.0, help="future seconds")
    s.add_argument("--stride", type=float, default=1.0, help="seconds between windows of one recording")
    s.add_argument("--range", type=float, default=100.0, help="+- metres longitudinally around the centre")
    s.add_argument("--adjacent-lanes", type=int, default=1, help="lanes on each side of the centre's lane")
    s.add_argument("--order", choices=["lane", "longitudinal"], default="lane", help="canonical vehicle order")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args) or 0
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"gstcn {args.cmd}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
