"""Data verbs: simulate, prepare, summary."""
from __future__ import annotations

import json
import sys

from ..data.clean import CleanConfig
from ..data.scenes import SceneConfig, SplitConfig
from ..data.tracks import LANE_NUMBERINGS, ROAD_FRAMES
from ..spec import ORDERS

_SCENE, _SPLIT, _CLEAN = SceneConfig(), SplitConfig(), CleanConfig()


def simulation_config(a):
    """The SimConfig of ``gstcn simulate``: the profile's settings, then the flags given."""
    from ..data.simulate import sim_config

    overrides = {} if a.tracker_noise is None else {"noise_lon": a.tracker_noise[0], "noise_lat": a.tracker_noise[1]}
    if a.lane_wander is not None:
        overrides["lane_wander"] = a.lane_wander
    # (its values are checked with the rest by data.simulate.check_simulation, before SUMO runs)
    return sim_config(a.profile, minutes=a.minutes, warmup_minutes=a.warmup, seed=a.seed, **overrides)


def cmd_simulate(a) -> int:
    from ..console import progress_bar
    from ..data.simulate import simulate

    cfg = simulation_config(a)
    with progress_bar("simulating (SUMO)") as bar:
        task = bar.add_task("sim", total=1.0)
        info = simulate(a.out, cfg, progress=lambda s, e: bar.update(task, completed=min(s / e, 1.0)))
        bar.update(task, completed=1.0)
    print(json.dumps(info, indent=2))
    return 0


def scene_config(a) -> SceneConfig:
    return SceneConfig(hist_seconds=a.history, fut_seconds=a.future, stride_seconds=a.stride,
                       lon_range=a.range, adjacent_lanes=a.adjacent_lanes, order=a.order,
                       centre_future_seconds=a.centre_future)


def cmd_prepare(a) -> int:
    from ..data.prepare import prepare, summarize

    split = SplitConfig(method=a.split, fractions=tuple(a.fractions), block_seconds=a.block, seed=a.seed,
                        test_sites=tuple(a.test_sites or ()), folds=a.folds, fold=a.fold)
    clean = CleanConfig(max_speed=a.max_speed, max_accel=a.max_accel, max_gap=a.max_gap)
    ds = prepare(a.inputs, a.out, scene_config(a), split, clean, location=a.location, clean=not a.no_clean,
                 log=lambda m: print(m, file=sys.stderr), road_frame=a.road_frame, lanes=a.lanes)
    print_summary(summarize(ds))
    return 0


def print_summary(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"prepared dataset: {s['source']}")
    t.add_column("what")
    t.add_column("value", justify="right")
    vps = s["vehicles_per_scene"]
    g = s.get("recording_groups", {})
    rows = [("recordings", s["recordings"]),
            ("recording groups (recordings sharing vehicle-moments; linked pairs)",
             f"{g.get('groups')} ({g.get('recordings_sharing_moments')}; {g.get('linked_pairs')})"),
            ("vehicles", s["vehicles"]), ("5 Hz samples", s["samples_5hz"]),
            ("scenes (windows)", s["scenes"]),
            ("vehicles per scene (mean / min / median / max)",
             f"{vps['mean']:.1f} / {vps['min']} / {vps['median']:.0f} / {vps['max']}"),
            (f"windows per split ({s['split_method']})",
             " / ".join(f"{k} {v}" for k, v in s["windows_per_split"].items())),
            ("distinct moments (window starts) / recording groups per split",
             " / ".join(f"{k} {v['moments']} / {v['groups']}" for k, v in s.get("traffic_per_split", {}).items())),
            ("speed m/s (mean, p5, p95)",
             f"{s['speed_mps']['mean']:.1f}, {s['speed_mps']['p5']:.1f}, {s['speed_mps']['p95']:.1f}"),
            ("lane changes (vehicles changing lane)", f"{s['lane_changes']} ({s['vehicles_changing_lane']})"),
            ("history / future points at Hz", f"{s['history_points']} / {s['future_points']} at {s['hz']:g}")]
    if "road_frame" in s:  # CommonRoad sources
        rows.append(("lanelets read as (--road-frame; --lanes)", f"{s['road_frame']}; {s['lanes']}"))
    if s.get("centre_future_points", s["future_points"]) < s["future_points"]:
        rows.append(("centre observed for (--centre-future)", f"{s['centre_future_points']} future points"))
    for site, n in s.get("scenes_per_site", {}).items():
        rows.append((f"site {site}: scenes train / val / test", f"{n['train']} / {n['val']} / {n['test']}"))
    for k, v in s["preprocessing"].items():
        rows.append((f"preprocessing: {k}", v))
    for k, v in rows:
        t.add_row(str(k), str(v))
    Console().print(t)


def cmd_summary(a) -> int:
    from ..data.prepare import summarize
    from ..data.scenes import SceneDataset

    s = summarize(SceneDataset.load(a.data))
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        print_summary(s)
    return 0


def add_scene_args(s) -> None:
    c = _SCENE
    s.add_argument("--history", type=float, default=c.hist_seconds, help="history seconds (plus the current point)")
    s.add_argument("--future", type=float, default=c.fut_seconds, help="future seconds")
    s.add_argument("--stride", type=float, default=c.stride_seconds, help="seconds between windows of one recording")
    s.add_argument("--centre-future", type=float, metavar="SECONDS",
                   help="a centre vehicle needs only this much of its future observed (default: the whole "
                        "--future); for training scenes of sites whose tracks are shorter than a window, e.g. "
                        "MONA-Merge; the loss and metrics count only observed future points")
    s.add_argument("--range", type=float, default=c.lon_range, help="+- metres longitudinally around the centre")
    s.add_argument("--adjacent-lanes", type=int, default=c.adjacent_lanes,
                   help="lanes on each side of the centre's lane")
    s.add_argument("--order", choices=list(ORDERS), default=c.order,
                   help="canonical vehicle order (part of the scene spec: a model reads the order it was trained in)")


def add_commonroad_args(s) -> None:
    """How a CommonRoad file is read (road frame, lane numbers): for prepare, and replay, which reads files
    the same way."""
    s.add_argument("--road-frame", choices=list(ROAD_FRAMES), default=ROAD_FRAMES[0],
                   help=f"CommonRoad: lon/lat along the longest lane (frenet), along the lane the others run "
                        f"parallel to (frenet-parallel; the longest is often an auxiliary lane that bends against "
                        f"the others), or one rotation (rigid); default {ROAD_FRAMES[0]}")
    s.add_argument("--lanes", choices=list(LANE_NUMBERINGS), default=LANE_NUMBERINGS[0],
                   help="CommonRoad: every point's lane from where the lanelets' left bounds lie at its position "
                        "(geometry, default), or a lanelet's lane as 1 + its left neighbours (lanelets, the default "
                        "before 2026-12-24; wrong on networks whose lanelets lack neighbour links or overlap, e.g. "
                        "MONA's)")


def register(sub) -> None:
    s = sub.add_parser("simulate", help="generate freeway traffic with SUMO, written as an NGSIM text file")
    s.add_argument("--minutes", type=float, default=5.0, help="recorded minutes (after the warm-up)")
    s.add_argument("--warmup", type=float, default=3.0, help="warm-up minutes, not recorded")
    s.add_argument("--seed", type=int, default=0, help="SUMO random seed (same seed, same file)")
    s.add_argument("--profile", default="demo", choices=["demo", "us101"],
                   help="traffic settings: demo (stop-and-go congestion) or us101 (closer to NGSIM US-101's "
                        "speeds and constant-velocity errors; data/simulate.py, PROFILES)")
    s.add_argument("--tracker-noise", type=float, nargs=2, metavar=("LON", "LAT"),
                   help="white Gaussian noise added to the recorded positions along / across the road (m, "
                        "standard deviations), instead of the profile's (us101: 0.06 0.03; demo: 0 0)")
    s.add_argument("--lane-wander", type=float, metavar="SIGMA",
                   help="cars drift at random within their lane (SUMO's lateral imperfection lcSigma of the "
                        "sublane model; default 0: lane keepers sit exactly on the lane centre)")
    s.add_argument("--out", required=True, help="output file (NGSIM original text layout)")
    s.set_defaults(fn=cmd_simulate)

    s = sub.add_parser("prepare", help="NGSIM / CommonRoad / simulated files -> cached training scenes")
    s.add_argument("inputs", nargs="+",
                   help="files or folders (searched with their subfolders): NGSIM .txt/.csv, CommonRoad .xml")
    s.add_argument("--out", required=True, help="output .npz")
    s.add_argument("--location", help="NGSIM US DOT CSV: keep only this Location (e.g. us-101, i-80)")
    add_commonroad_args(s)
    add_scene_args(s)
    s.add_argument("--split", choices=["time", "vehicle", "random"], default=_SPLIT.method,
                   help="time blocks (no leakage, default), centre vehicle id, or random windows (the paper)")
    s.add_argument("--fractions", type=float, nargs=3, default=list(_SPLIT.fractions), help="train val test")
    s.add_argument("--block", type=float, default=_SPLIT.block_seconds, help="time-block length in s for --split time")
    s.add_argument("--seed", type=int, default=_SPLIT.seed, help="split seed")
    s.add_argument("--folds", type=int, default=0, metavar="K",
                   help="cross-validation: the split's keys (time blocks; vehicles; windows) dealt into K folds by "
                        "--seed, fold --fold the test split and the others train and val by --fractions' first two "
                        "(K files with --fold 0..K-1 test every key once; `gstcn evaluate --cross-fitted` pools them)")
    s.add_argument("--fold", type=int, default=0, help="with --folds: the fold that is the test split")
    s.add_argument("--test-sites", nargs="+", metavar="SITE",
                   help="hold these sites out whole as the test split (cross-site evaluation; `gstcn summary` "
                        "lists the sites, e.g. USA_US101, C-DEU_MONAEast); the rest is split into train and val")
    s.add_argument("--no-clean", action="store_true", help="skip implausible-point removal and PCHIP filling")
    s.add_argument("--max-speed", type=float, default=_CLEAN.max_speed, help="m/s, jump detection")
    s.add_argument("--max-accel", type=float, default=_CLEAN.max_accel, help="m/s^2, spike detection at 10 Hz")
    s.add_argument("--max-gap", type=float, default=_CLEAN.max_gap, help="s, longest gap filled by PCHIP")
    s.set_defaults(fn=cmd_prepare)

    s = sub.add_parser("summary", help="print what a prepared dataset holds")
    s.add_argument("data", help="prepared .npz")
    s.add_argument("--json", action="store_true", help="JSON instead of a table")
    s.set_defaults(fn=cmd_summary)
