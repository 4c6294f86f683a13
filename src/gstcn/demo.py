"""`gstcn demo`: the whole pipeline on simulated traffic, no data needed, minutes on a 2-core CPU."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def run_demo(out: Path, minutes: float = 6.0, seed: int = 0, train_minutes: float = 6.0) -> dict:
    from rich.console import Console

    from .console import progress_bar
    from .data.prepare import prepare, summarize
    from .data.scenes import SceneDataset, SplitConfig
    from .data.simulate import SimConfig, simulate
    from .errors import ConfigError
    from .evaluation.evaluate import evaluate_all, format_table, write_report
    from .evaluation.figures import plot_scene
    from .evaluation.tables import write_json
    from .models.checkpoint import load_model
    from .models.registry import build_model, display, make_config
    from .training.train import TrainConfig, has_run, train

    if not (minutes > 0 and train_minutes > 0):  # (before a minute of simulation is spent)
        raise ConfigError(f"--minutes {minutes:g} / --train-minutes {train_minutes:g}: both must be more than 0")
    con = Console()
    out.mkdir(parents=True, exist_ok=True)
    run = out / "run"
    data = out / f"scenes-{minutes:g}min-seed{seed}.npz"  # one per simulation: another never overwrites it
    # what this folder's demo simulates: another --minutes / --seed is refused before a minute is simulated (a
    # folder of an earlier version has no such record: its run's own resume check compares the scenes)
    settings, wanted = out / "demo-settings.json", {"minutes": minutes, "seed": seed}
    if settings.exists():
        try:
            had = json.loads(settings.read_text())
        except ValueError as exc:
            raise ConfigError(f"{settings}: unreadable ({exc}); remove it, or use another --out") from None
        if had != wanted and has_run(run):
            raise ConfigError(f"{out} holds the demo of --minutes {had.get('minutes')} --seed {had.get('seed')} "
                              f"({run} trained on its scenes); use another --out or remove {run}")
    write_json(settings, wanted)
    t_all = time.perf_counter()
    sim = out / f"sumo-{minutes:g}min-seed{seed}.txt"
    if not sim.exists():
        con.rule("1/5 simulate freeway traffic (SUMO)")
        with progress_bar("simulating") as bar:
            task = bar.add_task("sim", total=1.0)
            info = simulate(sim, SimConfig(minutes=minutes, seed=seed),
                            progress=lambda s, e: bar.update(task, completed=min(s / e, 1.0)))
        con.print(info)
    con.rule("2/5 prepare scenes")
    if data.exists():  # (prepared from this simulation, which is never rewritten)
        ds = SceneDataset.load(data)
    else:  # time blocks of 30 s: train / val / test never share a moment of the recording
        ds = prepare([sim], data, split_cfg=SplitConfig(method="time", block_seconds=30.0, seed=seed),
                     log=con.print)
    splits = summarize(ds)["windows_per_split"]
    con.print(splits)
    empty = [k for k in ("train", "val", "test") if not len(ds.indices(k))]
    if empty:  # say so now, not after the training
        raise ConfigError(f"--minutes {minutes:g}: the simulation gave no {' / '.join(empty)} scenes (the demo "
                          f"splits it into 30 s blocks); simulate at least 2 minutes")
    con.rule("3/5 train GSTCN")
    done = run / "done.json"  # a finished training is reused: a second call would train another budget's epochs
    if done.exists():
        try:
            best = run / "checkpoints" / Path(json.loads(done.read_text())["best"]).name
        except (ValueError, KeyError) as exc:
            raise ConfigError(f"{done}: unreadable ({exc!r}); remove it to train the demo's model on") from None
        con.print(f"{run} has finished training: {best}")
    else:
        budget = max(1, round(train_minutes * 60))
        best = train(data, run, make_config("gstcn"), TrainConfig(epochs=200, patience=12, seed=seed),
                     resume=has_run(run), max_time=f"00:00:{budget // 60:02d}:{budget % 60:02d}")
        write_json(done, {"best": Path(best).name})
    con.rule("4/5 evaluate against the constant-velocity Kalman filter")
    model = load_model(best)
    rep = evaluate_all({display("gstcn"): model, display("cv"): build_model("cv", spec=ds.spec)}, ds, "test", k=5,
                       seed=seed)
    rep["data"] = f"SUMO simulation, {minutes:g} min, seed {seed}"
    write_report(rep, out / "evaluation")
    con.print(f"RMSE (m) on {rep['scenes']} test scenes; best-of-5 = per vehicle the sampled trajectory "
              f"with the lowest ADE")
    print(format_table(rep), flush=True)
    con.rule("5/5 figure")
    test = ds.indices("test")
    scene = int(test[np.argmax(ds.sc_n[test])])  # the busiest test scene
    fig = plot_scene(model, ds, scene, out / "scene.png")
    elapsed = time.perf_counter() - t_all
    summary = {"simulation": str(sim), "data": str(data), "checkpoint": str(best), "figure": str(fig),
               "evaluation": str(out / "evaluation.json"), "minutes_total": elapsed / 60}
    write_json(out / "demo.json", summary)
    con.print(summary)
    return summary


