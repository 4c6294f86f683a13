"""Realistic freeway traffic from SUMO (optional extra ``gstcn[sim]`` = eclipse-sumo), written as NGSIM.

Network (US-101-like, straight, x along the road):
  approach (600 m, 5 lanes) -> study section (640 m, 5 lanes + auxiliary lane between an on-ramp at its
  start and an off-ramp at its end) -> 120 m of 5 lanes -> zipper merge to 4 lanes (the bottleneck whose
  queue spills back into the study section as stop-and-go waves) -> 500 m exit.
Demand is stepped over the recording in three equal phases: mild, moderate, congested (mainline
4000 -> 6500 -> 7800 veh/h plus ramp flows), after a warm-up at moderate demand that fills the road.
Car following EIDM with driver imperfection, lane changes SL2015 with 0.8 m lateral resolution (smooth
S-shaped lane changes of a few seconds), 0.1 s steps. Only the study section is recorded (10 Hz) and
written in the original NGSIM text layout (feet, front bumper, Lane_ID 1 = leftmost), so it goes through
exactly the same reader as real NGSIM files. The same seed and SUMO version give the same file.
"""
from __future__ import annotations

import re
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import ConfigError
from ..spec import DEFAULT_SPEC

LANE_W = 3.66  # 12 ft
STUDY_LEN = 640.0
APPROACH_LEN = 600.0
MERGE_AT = 120.0  # bottleneck this far downstream of the study section


@dataclass
class SimConfig:
    minutes: float = 5.0  # recorded
    warmup_minutes: float = 3.0
    seed: int = 0
    mainline_vph: tuple[float, float, float] = (4000.0, 6500.0, 7800.0)
    onramp_vph: tuple[float, float, float] = (500.0, 700.0, 900.0)
    offramp_share: float = 0.12  # of mainline traffic leaving at the off-ramp
    truck_share: float = 0.05
    # car drivers (EIDM car following, SL2015 lane changing); trucks keep their own values
    car_accel: float = 2.6  # m/s^2
    car_decel: float = 4.5  # m/s^2, comfortable braking
    car_tau: float = 1.2  # s, desired time headway
    car_sigma: float = 0.3  # driver imperfection (0.1 and 0.2 gave the same traffic statistics with EIDM)
    lc_speed_gain: float = 1.0  # eagerness to change lanes for speed
    # SL2015's lcSigma, its lateral imperfection: a random drift of a car within its lane. At 0 a lane keeper
    # sits exactly on the lane centre, so a quiet simulated track has no lateral motion at all, which real
    # drivers do not do (MONA's lane keepers: a lateral two-point CV error of 2.5-7 cm at 1 s for half the points)
    lane_wander: float = 0.0
    road_speed: float = 29.1  # m/s, speed limit of the mainline (65 mph)
    # white Gaussian noise added to the recorded positions (m), standing in for a tracker's error:
    # SUMO's positions are exact, while NGSIM's two-point velocities carry the noise of video tracking
    noise_lon: float = 0.0
    noise_lat: float = 0.0


# Named settings of SimConfig. "demo": the original congestion scenario (stop-and-go waves from the
# bottleneck; two-point CV errors 0.79 / 2.72 / 5.65 / 9.42 / 13.91 m at 1..5 s on a 5-minute run, median
# speed 23 m/s). "us101": chosen by scripts/traffic_stats.py to be closer to the shared NGSIM US-101 scenes
# (median speed 12.6 against 13.7 m/s, 14% against 10% of the time below 5 m/s, CV errors 0.69 / 1.83 /
# 3.50 / 5.67 / 8.27 m against 0.75 / 1.84 / 3.24 / 4.90 / 6.88 m, lateral 0.29..1.77 against 0.26..1.64 m):
# a 17 m/s limit, gentler drivers, fewer lane changes for speed, and tracker-like position noise.
PROFILES: dict[str, dict] = {
    "demo": {},
    "us101": {"car_accel": 1.5, "car_decel": 3.0, "lc_speed_gain": 0.5, "road_speed": 17.0,
              "mainline_vph": (5000.0, 5750.0, 6500.0), "noise_lon": 0.06, "noise_lat": 0.03},
}


def sim_config(profile: str = "demo", **overrides) -> SimConfig:
    if profile not in PROFILES:
        raise ValueError(f"unknown simulation profile {profile!r}; known: {', '.join(PROFILES)}")
    return SimConfig(**{**PROFILES[profile], **overrides})


def sumo_home() -> Path:
    try:
        import sumo  # eclipse-sumo wheel
    except ImportError as exc:
        raise RuntimeError("the simulator needs the optional extra: pip install 'gstcn[sim]' (eclipse-sumo)") from exc
    return Path(sumo.SUMO_HOME)


def _bin(name: str) -> str:
    return str(sumo_home() / "bin" / name)


def _write_network(d: Path, road_speed: float = 29.1) -> Path:
    y_main = 0.0  # left road edge (lanes spread to the right = negative y)
    ramp_y = -6 * LANE_W - 40.0
    nodes = f"""<nodes>
  <node id="a0" x="{-APPROACH_LEN}" y="{y_main}"/>
  <node id="s0" x="0" y="{y_main}"/>
  <node id="s1" x="{STUDY_LEN}" y="{y_main}"/>
  <node id="m0" x="{STUDY_LEN + MERGE_AT}" y="{y_main}" type="zipper"/>
  <node id="x0" x="{STUDY_LEN + MERGE_AT + 500}" y="{y_main}"/>
  <node id="r0" x="-400" y="{ramp_y}"/>
  <node id="o1" x="{STUDY_LEN + 300}" y="{ramp_y}"/>
</nodes>"""
    # ramps end / start parallel to the mainline, otherwise netconvert builds huge junctions
    ry = -5 * LANE_W - LANE_W / 2
    edges = f"""<edges>
  <edge id="approach" from="a0" to="s0" numLanes="5" speed="{road_speed}" spreadType="right" width="3.66"/>
  <edge id="study" from="s0" to="s1" numLanes="6" speed="{road_speed}" spreadType="right" width="3.66"/>
  <edge id="down" from="s1" to="m0" numLanes="5" speed="{road_speed}" spreadType="right" width="3.66"/>
  <edge id="exit" from="m0" to="x0" numLanes="4" speed="{road_speed}" spreadType="right" width="3.66"/>
  <edge id="onramp" from="r0" to="s0" numLanes="1" speed="20" spreadType="center" width="3.66"
        shape="-400,{ramp_y} -150,{ry - 4} -60,{ry} 0,{ry}"/>
  <edge id="offramp" from="s1" to="o1" numLanes="1" speed="20" spreadType="center" width="3.66"
        shape="{STUDY_LEN},{ry} {STUDY_LEN + 60},{ry} {STUDY_LEN + 150},{ry - 4} {STUDY_LEN + 300},{ramp_y}"/>
</edges>"""
    cons = """<connections>
  <connection from="onramp" to="study" fromLane="0" toLane="0"/>
  <connection from="approach" to="study" fromLane="0" toLane="1"/>
  <connection from="approach" to="study" fromLane="1" toLane="2"/>
  <connection from="approach" to="study" fromLane="2" toLane="3"/>
  <connection from="approach" to="study" fromLane="3" toLane="4"/>
  <connection from="approach" to="study" fromLane="4" toLane="5"/>
  <connection from="study" to="offramp" fromLane="0" toLane="0"/>
  <connection from="study" to="down" fromLane="1" toLane="0"/>
  <connection from="study" to="down" fromLane="2" toLane="1"/>
  <connection from="study" to="down" fromLane="3" toLane="2"/>
  <connection from="study" to="down" fromLane="4" toLane="3"/>
  <connection from="study" to="down" fromLane="5" toLane="4"/>
</connections>"""
    (d / "net.nod.xml").write_text(nodes)
    (d / "net.edg.xml").write_text(edges)
    (d / "net.con.xml").write_text(cons)
    net = d / "net.net.xml"
    subprocess.run([_bin("netconvert"), "-n", str(d / "net.nod.xml"), "-e", str(d / "net.edg.xml"),
                    "-x", str(d / "net.con.xml"), "-o", str(net), "--no-turnarounds", "true",
                    "--offset.disable-normalization", "true",
                    "--junctions.limit-turn-speed", "-1", "--no-warnings", "true"],
                   check=True, capture_output=True)
    return net


def _write_routes(d: Path, cfg: SimConfig) -> Path:
    warm = cfg.warmup_minutes * 60.0
    phase = cfg.minutes * 60.0 / 3.0
    # (begin, end, mainline, onramp); the warm-up uses the moderate demand
    periods = [(0.0, warm, cfg.mainline_vph[1], cfg.onramp_vph[1])]
    for k in range(3):
        periods.append((warm + k * phase, warm + (k + 1) * phase, cfg.mainline_vph[k], cfg.onramp_vph[k]))
    lines = ['<routes>',
             f'  <vType id="car" vClass="passenger" length="4.6" width="1.8" minGap="2.0" maxSpeed="36" '
             f'accel="{cfg.car_accel}" decel="{cfg.car_decel}" carFollowModel="EIDM" tau="{cfg.car_tau}" '
             f'laneChangeModel="SL2015" lcStrategic="1.0" lcCooperative="0.8" lcSpeedGain="{cfg.lc_speed_gain}" '
             'lcKeepRight="0.3" lcSublane="1.0" latAlignment="center" '
             f'lcSigma="{cfg.lane_wander}" maxSpeedLat="1.0" speedFactor="normc(1.05,0.1,0.75,1.35)" '
             f'sigma="{cfg.car_sigma}" '
             'probability="{:.3f}"/>'.format(1 - cfg.truck_share),
             '  <vType id="truck" vClass="truck" length="12.0" width="2.5" minGap="2.5" maxSpeed="28" accel="1.2" '
             'decel="3.5" carFollowModel="EIDM" tau="1.5" laneChangeModel="SL2015" lcStrategic="1.0" '
             'lcCooperative="0.8" lcSpeedGain="0.5" lcKeepRight="1.0" lcSublane="1.0" latAlignment="center" '
             'maxSpeedLat="0.7" speedFactor="normc(0.95,0.05,0.8,1.1)" sigma="0.2" '
             'probability="{:.3f}"/>'.format(cfg.truck_share),
             '  <vTypeDistribution id="mix" vTypes="car truck"/>',
             '  <route id="through" edges="approach study down exit"/>',
             '  <route id="leave" edges="approach study offramp"/>',
             '  <route id="join" edges="onramp study down exit"/>',
             '  <route id="joinleave" edges="onramp study offramp"/>']
    for i, (b, e, main, ramp) in enumerate(periods):
        if e <= b:
            continue
        off = cfg.offramp_share
        for rid, vph, lane in (("through", main * (1 - off), "random"), ("leave", main * off, "random"),
                               ("join", ramp * 0.9, "0"), ("joinleave", ramp * 0.1, "0")):
            lines.append(f'  <flow id="{rid}{i}" route="{rid}" type="mix" begin="{b:.1f}" end="{e:.1f}" '
                         f'vehsPerHour="{vph:.1f}" departLane="{lane}" departSpeed="max" departPos="base"/>')
    lines.append('</routes>')
    path = d / "routes.rou.xml"
    path.write_text("\n".join(lines))
    return path


def run_sumo(cfg: SimConfig, workdir: Path, progress=None) -> Path:
    """Run SUMO; returns the FCD CSV of the study section. ``progress(sim_seconds, total_seconds)``."""
    net = _write_network(workdir, cfg.road_speed)
    routes = _write_routes(workdir, cfg)
    (workdir / "edges.txt").write_text("edge:study\n")
    fcd = workdir / "fcd.csv"
    warm = cfg.warmup_minutes * 60.0
    end = warm + cfg.minutes * 60.0
    cmd = [_bin("sumo"), "-n", str(net), "-r", str(routes), "--step-length", "0.1", "--begin", "0",
           "--end", f"{end:.1f}", "--seed", str(cfg.seed), "--lateral-resolution", "0.8",
           "--fcd-output", str(fcd), "--fcd-output.attributes", "x,y,angle,type,speed,lane,acceleration",
           "--device.fcd.begin", f"{warm:.1f}", "--fcd-output.filter-edges.input-file", str(workdir / "edges.txt"),
           "--time-to-teleport", "-1", "--no-warnings", "true", "--step-log.period", "100",
           "--default.emergencydecel", "decel", "--collision.action", "warn", "--no-step-log", "false"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    buf = ""
    tail = []
    while True:
        ch = proc.stdout.read(256)
        if not ch:
            break
        buf += ch
        parts = re.split(r"[\r\n]", buf)
        buf = parts[-1]
        for line in parts[:-1]:
            m = re.search(r"Step #([0-9.]+)", line)
            if m and progress:
                progress(float(m.group(1)), end)
            elif line.strip():
                tail = (tail + [line])[-20:]
    if proc.wait() != 0:
        raise RuntimeError("sumo failed:\n" + "\n".join(tail))
    return fcd


def fcd_to_tracks(fcd: Path) -> pd.DataFrame:
    """SUMO FCD CSV (study edge only) -> tracks table in the road frame (centres, metres, lanes 1..6)."""
    df = pd.read_csv(fcd, sep=";")
    cols = {c: c.split("_", 1)[1] if c.startswith("vehicle_") else c for c in df.columns}
    df = df.rename(columns=cols)
    df = df.dropna(subset=["id", "x", "y"])
    df = df[df["lane"].astype(str).str.startswith("study_")]
    if df.empty:
        raise RuntimeError(f"{fcd}: no vehicle was recorded on the study section")
    ids, vid = np.unique(df["id"].astype(str).to_numpy(), return_inverse=True)
    # integer ids in order of first appearance (stable across runs with the same seed)
    first_t = pd.Series(df["timestep_time"].to_numpy()).groupby(vid).min()
    rank = np.argsort(np.argsort(first_t.to_numpy(), kind="stable"), kind="stable") + 1
    lane_idx = df["lane"].astype(str).str.rsplit("_", n=1).str[1].astype(int).to_numpy()
    is_truck = df["type"].astype(str).str.startswith("truck").to_numpy()
    length = np.where(is_truck, 12.0, 4.6)
    # SUMO x, y are the front bumper centre; y = 0 is the left road edge, lanes to the right
    return pd.DataFrame({
        "recording": "sumo", "vehicle_id": rank[vid].astype(np.int64),
        "frame": np.round(df["timestep_time"].to_numpy() * 10).astype(np.int64),
        "lon": df["x"].to_numpy(float) - length / 2.0, "lat": -df["y"].to_numpy(float),
        "lane": 6 - lane_idx, "length": length, "width": np.where(is_truck, 2.5, 1.8),
        "vclass": np.where(is_truck, 3, 2), "speed": df["speed"].to_numpy(float),
        "accel": df["acceleration"].to_numpy(float) if "acceleration" in df else 0.0,
    }).sort_values(["vehicle_id", "frame"], kind="stable")


SEED_LIMIT = 2**31  # SUMO's --seed is a C int


def check_simulation(cfg: SimConfig, out: Path) -> list[str]:
    """What SUMO would fail on, or silently read otherwise, refused before it runs, naming the option: durations
    and noises that are not finite or out of range, a seed SUMO cannot take, and an --out that is a folder or
    not an NGSIM text file name (``gstcn prepare`` reads a file by its suffix). Returns warnings: a simulation
    shorter than one scene of the default spec (a shorter --history / --future may still find scenes)."""
    checks = (("--minutes", cfg.minutes, cfg.minutes > 0, "more than 0"),
              ("--warmup", cfg.warmup_minutes, cfg.warmup_minutes >= 0, "at least 0"),
              ("--tracker-noise (along)", cfg.noise_lon, cfg.noise_lon >= 0, "a standard deviation in metres, >= 0"),
              ("--tracker-noise (across)", cfg.noise_lat, cfg.noise_lat >= 0, "a standard deviation in metres, >= 0"),
              ("--lane-wander", cfg.lane_wander, cfg.lane_wander >= 0, "SUMO's lcSigma, >= 0"))
    for flag, value, ok, want in checks:
        if not (np.isfinite(value) and ok):
            raise ConfigError(f"{flag} {value}: {want}")
    if not (isinstance(cfg.seed, (int, np.integer)) and 0 <= cfg.seed < SEED_LIMIT):
        raise ConfigError(f"--seed {cfg.seed}: SUMO takes 0 .. {SEED_LIMIT - 1}")
    if out.is_dir():
        raise ConfigError(f"--out {out}: a folder; give the NGSIM text file to write (e.g. {out / 'sim.txt'})")
    if out.suffix.lower() != ".txt":
        raise ConfigError(f"--out {out}: the simulation is written as an NGSIM text file: give it a .txt name")
    history, future = (DEFAULT_SPEC.hist_steps - 1) * DEFAULT_SPEC.dt, DEFAULT_SPEC.fut_steps * DEFAULT_SPEC.dt
    if cfg.minutes * 60 < history + future:  # gstcn prepare finds no scene of the default spec in it
        return [f"--minutes {cfg.minutes:g}: {cfg.minutes * 60:.3g} s of traffic, shorter than one scene of the "
                f"default spec ({history:g} s of history and {future:g} s of future): gstcn prepare will find no "
                "scene in it unless --history and --future are shorter"]
    return []


def simulate(out: str | Path, cfg: SimConfig | None = None, progress=None, keep_workdir: str | None = None) -> dict:
    """Simulate and write an NGSIM text-layout file to ``out``. Returns a short summary."""
    from .ngsim import write_ngsim

    cfg = cfg or SimConfig()
    out = Path(out)
    for w in check_simulation(cfg, out):
        print(f"warning: {w}", file=sys.stderr)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="gstcn-sumo-") as tmp:
        work = Path(keep_workdir) if keep_workdir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        fcd = run_sumo(cfg, work, progress)
        tracks = fcd_to_tracks(fcd)
    if cfg.noise_lon > 0 or cfg.noise_lat > 0:
        rng = np.random.default_rng(cfg.seed)
        tracks["lon"] += rng.normal(0.0, cfg.noise_lon, len(tracks))
        tracks["lat"] += rng.normal(0.0, cfg.noise_lat, len(tracks))
    tmp_out = out.with_name(out.name + ".tmp")
    write_ngsim(tracks, tmp_out, layout="txt")
    tmp_out.replace(out)
    lc = (tracks["lane"].diff().fillna(0) != 0) & (tracks["vehicle_id"].diff().fillna(1) == 0)
    return {"file": str(out), "rows": int(len(tracks)), "vehicles": int(tracks["vehicle_id"].nunique()),
            "lane_changes": int(lc.sum()), "mean_speed_mps": float(tracks["speed"].mean()),
            "min_speed_mps": float(tracks["speed"].min()), "seed": cfg.seed, "minutes": cfg.minutes,
            "config": asdict(cfg)}
