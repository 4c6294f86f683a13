"""The paper's section IV as `gstcn experiment <name>`; `paper` runs them all into one report.

Every experiment trains what it needs through the runner's cache (so `paper` trains the full GSTCN once
and reuses it), evaluates on the same test scenes and writes <name>.md/.csv/.json (+ figures).
"""
from __future__ import annotations

import json

import numpy as np

from ..evaluation import tables
from ..evaluation.mixture import modes_of
from ..models import registry
from . import quoted
from .corruption import CaseOne, CaseTwo, SameVehiclesAsCaseTwo
from .runner import Column, Runner, Table, summary_of

BASELINES = tuple(registry.names(trained=True, baseline=True))  # V-LSTM, CS-LSTM, CS-LSTM-M
UNTRAINED = tuple(registry.names(trained=False))  # CV


def _main_columns(r: Runner) -> list[Column]:
    cols = [r.column("gstcn", "GSTCN", seeds=r.preset.seeds)]
    cols += [r.column(a, seeds=r.preset.seeds) for a in BASELINES]
    cols += [r.column(a) for a in UNTRAINED]
    return cols


def all_vehicles(r: Runner) -> dict:
    t = Table("all-vehicles", "Predicting all vehicles (paper: Table of MATF / GRIP-ALL / GSTCN)",
              _main_columns(r), quoted.ALL_VEHICLES,
              text="Every vehicle of every test scene is scored. MATF (needs scene images) and GRIP-ALL are not "
                   "implemented; their numbers are quoted. The measured baselines predict every vehicle too.")
    return r.write(t, who="all")


def one_vehicle(r: Runner) -> dict:
    cols = _main_columns(r)
    cols[0].label = "GSTCN-ONE"
    t = Table("one-vehicle", "Predicting the centre vehicle (paper: Table of CV / V-LSTM / C-VGMM+VIM / CS-LSTM-M / "
              "CS-LSTM / GRIP / GSTCN-ONE)", cols, quoted.ONE_VEHICLE,
              text="The centre vehicle of each test scene is scored (GSTCN-ONE: the same GSTCN as above, read at "
                   "the centre vehicle, as the paper does). Not runnable here, quoted only: "
                   + "; ".join(f"{k}: {v}" for k, v in quoted.NOT_RUNNABLE.items()) + ".")
    return r.write(t, who="centre")


def _mixture_columns(r: Runner) -> list[Column]:
    """The baselines with modes (CS-LSTM-M's six maneuvers) scored as the mixture they predict: its NLL and
    highest-density regions (``evaluation/mixture.py``), where their own columns hold the most probable
    maneuver's, as the paper's RMSE tables do."""
    cols = []
    for a in BASELINES:
        models = [r.model(a, s) for s in r.preset.seeds]
        if modes_of(models[0]) is not None:
            cols.append(Column(f"{registry.display(a)} (mixture)", [r.evaluate(m, k=0, mixture=True) for m in models]))
    return cols


def calibration(r: Runner) -> dict:
    """Per horizon, the fraction of true positions inside the predicted 68% / 95% ellipses and the NLL, for
    GSTCN and every baseline (mean over seeds; a baseline with modes also as its mixture), and the
    reliability figure."""
    from ..evaluation.figures import plot_reliability

    cols = _main_columns(r) + _mixture_columns(r)
    rows, report = [], {"split": "test", "scenes": len(r.test), "results": {}}
    for c in cols:
        ms = [res["mean"] for res in c.results]
        if "coverage" not in ms[0]:
            continue
        cov = {lv: np.mean([m["coverage"][lv] for m in ms], axis=0).tolist() for lv in ms[0]["coverage"]}
        nll = float(np.mean([m["nll"] for m in ms]))
        report["results"][c.label] = {"mean": {"coverage": cov, "nll": nll, "horizons_s": ms[0]["horizons_s"]}}
        for lv in ("0.68", "0.95"):
            row = {"model": c.label, "nominal": f"{float(lv):.0%}"}
            row.update({h: f"{v:.1%}" for h, v in zip(r.horizons, cov[lv])})
            row.update(nll=f"{nll:.3f}", seeds=len(ms))
            rows.append(row)
    md = ["## Calibration: true positions inside the predicted ellipses (all vehicles)", "",
          "A calibrated model's 68% ellipse holds 68% of the true positions; fewer: overconfident, more: "
          "underconfident. NLL: mean negative log-likelihood of the predicted distribution (bivariate Gaussian "
          "or Student-t) over all valid future points (lower is better). A row \"(mixture)\" scores a model with "
          "maneuver modes as the mixture it predicts: its NLL, and the share of true positions inside its "
          "highest-density region of each level (the ellipse of a single mode); the model's own row is its most "
          "probable maneuver's, as in the RMSE tables. Mean over seeds.", "", tables.markdown(rows), "",
          "![calibration](calibration.png)"]
    plot_reliability(report, r.out / "calibration.png")
    js = {"name": "calibration", "measured": report["results"]}
    r._save("calibration", "\n".join(md) + "\n", rows, js)
    return js


def size_speed(r: Runner) -> dict:
    from ..bench.infer import bench_infer

    res = bench_infer(vehicles=(120,), batches=(1,), repeats=r.preset.bench_repeats, warmup=3,
                      backends=("reference", "eager", "onnx"), baselines=BASELINES + UNTRAINED, device="cpu")
    rows = res["rows"]
    g = min((x for x in rows if x["path"].startswith("GSTCN") and x["kind"] != "reference"),
            key=lambda x: x["ms_per_vehicle"])
    md = ["## Model size and inference time per vehicle, 120 vehicles in one scene, batch 1", "",
          "| model | parameters | ms per vehicle (median) | ms per scene | x GSTCN (best path) |",
          "|---|---|---|---|---|"]
    for x in rows:
        md.append(f"| {x['path']} | {x['parameters']:,} | {x['ms_per_vehicle']:.4f} | {x['median_ms']:.2f} | "
                  f"{x['ms_per_vehicle'] / g['ms_per_vehicle']:.1f} |")
    for name, (p, ms) in quoted.SIZE_SPEED.items():
        md.append(f"| {name} (paper, quoted; GTX 1080 Ti) | {p:,} | {ms:.3f} | | |")
    m = res["machine"]
    md += ["", f"Measured in one run on {m.get('gpu', m['cpu'])} ({res['device']}, {m['threads']} threads, "
               f"torch {m['torch']}), {res['repeats']} timed calls after warm-up; `gstcn bench infer` gives "
               f"the full grid of vehicle counts and batch sizes."]
    tables.write_text(r.out / "size-speed.md", "\n".join(md) + "\n")
    tables.write_json(r.out / "size-speed.json", res)
    return res


def modules(r: Runner) -> dict:
    cols = [r.column("gstcn", "without GCN", use_gcn=False), r.column("gstcn", "without TDE", use_tde=False),
            r.column("gstcn", "without GRU", use_gru=False), r.column("gstcn", "full", seeds=r.preset.seeds)]
    return r.write(Table("modules", "Ablation of the modules (paper: without GCN / TDE / GRU)", cols,
                         quoted.MODULES), who="all")


def adjacency(r: Runner) -> dict:
    cols = [r.column("gstcn", "distance", adjacency="distance"), r.column("gstcn", "ones", adjacency="ones"),
            r.column("gstcn", "reciprocal", seeds=r.preset.seeds)]
    return r.write(Table("adjacency", "Weighted adjacency (paper: distance / ones / reciprocal of distance)", cols,
                         quoted.ADJACENCY), who="all")


def _gstcn_variant(r: Runner, label: str, **kw) -> Column:
    """The default GSTCN (1 GCN layer, 5 TDE layers, 32 hidden units) is the main model, with its seeds."""
    from ..models.gstcn import GSTCNConfig

    d = GSTCNConfig()
    kw = {k: v for k, v in kw.items() if getattr(d, k) != v}
    return r.column("gstcn", label, seeds=r.preset.seeds if not kw else None, **kw)


def layers(r: Runner) -> dict:
    cols = [_gstcn_variant(r, f"({a}+{b})", gcn_layers=a, tde_layers=b) for a, b in r.preset.layers]
    js = r.write(Table("layers", "Numbers of layers (alpha GCN + beta TDE) (paper: figure)", cols,
                       text="The paper shows this as a figure without numbers; the figure here is layers.png."),
                 modes=("mean",), who="all")
    _line_figure(r, "layers.png", [(c.label, summary_of(c.results, "mean", "all")) for c in cols],
                 "RMSE for (alpha GCN layers + beta TDE layers), deterministic means")
    return js


def gru_hidden(r: Runner) -> dict:
    cols = [_gstcn_variant(r, str(h), hidden=h) for h in r.preset.gru_hidden]
    q = {str(h): v for h, v in quoted.GRU_HIDDEN.items() if h in r.preset.gru_hidden}
    return r.write(Table("gru-hidden", "Hidden units of the GRUs (paper: 16 / 32 / 64 / 100 / 128)", cols, q),
                   who="all")


def _location_groups(lon_range: float):
    """Front / middle / rear by the longitudinal offset from the centre vehicle at t0, in thirds of the
    scene's +- ``lon_range`` m."""
    third = lon_range / 3

    def groups(b) -> dict:
        x, vm = b.hist[:, :, -1, 0], b.veh_mask
        return {"front": vm & (x > third), "middle": vm & (x.abs() <= third), "rear": vm & (x < -third)}
    return groups


def location(r: Runner) -> dict:
    third = r.spec.lon_range / 3
    col = r.column("gstcn", "GSTCN", seeds=r.preset.seeds, groups=_location_groups(r.spec.lon_range))
    cols = []
    for g in ("front", "middle", "rear"):
        res = [{"mean": x["groups"][g]} for x in col.results]
        cols.append(Column(g, res))
    js = r.write(Table("location", "Vehicles in the front, middle and rear of the scene (paper: figure)", cols,
                       text=f"Front / rear: more than {third:.1f} m ahead of / behind the centre vehicle at t0; "
                            f"middle: within {third:.1f} m (thirds of the +-{r.spec.lon_range:g} m scene). "
                            "The paper shows a figure without numbers."),
                 modes=("mean",), who="all")
    _line_figure(r, "location.png", [(c.label, summary_of(c.results, "mean", "all")) for c in cols],
                 "RMSE by location in the scene, deterministic means")
    return js


def robustness(r: Runner) -> dict:
    seeds = r.preset.seeds
    info = {}

    def case_one():
        c = CaseOne(r.ds.sc_n, r.test, seed=0)
        info["case1"] = c
        return c
    cols = [r.column("gstcn", "perfect", seeds=seeds),
            r.column("gstcn", "case I (partially missing)", seeds=seeds, transform_factory=case_one),
            r.column("gstcn", "perfect, Case II's vehicles", seeds=seeds,
                     transform_factory=lambda: SameVehiclesAsCaseTwo(seed=0)),
            r.column("gstcn", "case II (one vehicle missing)", seeds=seeds, transform_factory=lambda: CaseTwo(seed=0))]
    c1 = info["case1"]
    text = (f"Case I: {len(c1.selected)} of {c1.total_sequences} test history sequences chosen, "
            f"{c1.removed_points} of their {c1.observed_points_in_selected} observed points deleted and filled by "
            f"cubic Hermite interpolation. Case II: one non-centre vehicle removed from each test scene with two or "
            f"more vehicles; 'perfect, Case II's vehicles' scores the same remaining vehicles with perfect inputs, "
            f"so its difference to Case II is the effect of the missing vehicle alone. Seeded (seed 0).")
    js = r.write(Table("robustness", "Robustness to imperfect data (paper: perfect / Case I / Case II)", cols,
                       quoted.ROBUSTNESS, text=text), who="all")
    base = js["measured"]["perfect"]["mean"]["avg"]
    js["delta_avg_vs_perfect"] = {k: v["mean"]["avg"] - base for k, v in js["measured"].items()}
    return js


def qualitative(r: Runner) -> dict:
    from ..data.batching import collate_scenes
    from ..evaluation.figures import plot_scene

    model = r.model("gstcn", r.preset.seeds[0])
    ds, test = r.ds, r.test
    g = ds.gather(test)
    hm = g["hist_mask"]
    disp = np.where(hm[:, :, 1:] & hm[:, :, :-1], np.abs(np.diff(g["hist"][..., 0], axis=2)), np.nan)
    dt = ds.spec.dt
    speed = np.nanmean(disp, axis=(1, 2)) / dt
    n = ds.sc_n[test]
    picks = {"mild": int(test[np.nanargmax(np.where(n <= np.median(n), speed, -np.inf))]),
             "moderate": int(test[np.nanargmin(np.abs(speed - np.nanmedian(speed)))]),
             "congested": int(test[np.nanargmin(speed)])}
    md = ["## Predicted distributions in mild, moderate and congested traffic (paper: figure + appendix table)", "",
          f"Past trajectories dashed, ground truth solid, predicted density (all vehicles, all {ds.spec.fut_steps} "
          "steps) as colour, "
          "lane lines dashed grey, metres relative to the centre vehicle (red) at t0. Scenes chosen from the test "
          "split by mean speed: mild = fastest of the scenes with at most the median number of vehicles, "
          "congested = slowest, moderate = closest to the median speed.", ""]
    speeds = {}
    for name, s in picks.items():
        fig = plot_scene(model, ds, s, r.out / f"qualitative-{name}.png",
                         title=f"{name} traffic: test scene {s}, {int(ds.sc_n[s])} vehicles")
        md.append(f"![{name}]({fig.name})")
        b = collate_scenes(ds, [s])
        h = b.hist[0].numpy()
        m = b.hist_mask[0].numpy()
        tr = b.track[0].numpy()
        t0 = int(ds.sc_t0[s])
        lanes = ds.lane[ds.trk_off[tr] + (t0 - ds.trk_start[tr]) // ds.config.step]
        rank = {}
        rows = []
        for k in range(h.shape[0]):
            rank[lanes[k]] = rank.get(lanes[k], 0) + 1
            row = {"vehicle": f"Lane {lanes[k]}-{rank[lanes[k]]}", "id": int(ds.trk_vid[tr[k]])}
            for ts in (1, 2, 3):  # seconds into the history (points 5, 10, 15 at 5 Hz), as the paper's table
                i = int(round(ts * ds.spec.hz))
                ok = i < h.shape[1] and m[k, i] and m[k, i - 1]
                v = (h[k, i] - h[k, i - 1]) / dt if ok else (np.nan, np.nan)
                row[f"v_h@{ts}s"], row[f"v_v@{ts}s"] = round(float(v[0]), 2), round(float(v[1]), 2)
            rows.append(row)
        speeds[name] = {"scene": s, "vehicles": rows}
        md += ["", f"Speeds in the {name} scene (m/s; v_h along the road, v_v lateral, + = to the right), at 1, 2 "
                   f"and 3 s of the history:", "",
               "| vehicle | id | v_h 1 s | v_v 1 s | v_h 2 s | v_v 2 s | v_h 3 s | v_v 3 s |",
               "|---|---|---|---|---|---|---|---|"]
        for row in rows:
            md.append(f"| {row['vehicle']} | {row['id']} | " + " | ".join(
                f"{row[f'{c}@{ts}s']}" for ts in (1, 2, 3) for c in ("v_h", "v_v")) + " |")
        md.append("")
    tables.write_text(r.out / "qualitative.md", "\n".join(md) + "\n")
    tables.write_json(r.out / "qualitative.json", speeds)
    return speeds


def _line_figure(r: Runner, name: str, series, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, s in series:
        if not s:
            continue
        ax.errorbar(range(1, len(s["rmse"]) + 1), s["rmse"], yerr=s["std"], marker="o", capsize=3, label=label)
    ax.set_xticks(range(1, len(r.horizons) + 1), r.horizons)
    ax.set_xlabel("prediction horizon")
    ax.set_ylabel("RMSE (m)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(r.out / name, dpi=110)
    plt.close(fig)


EXPERIMENTS = {
    "all-vehicles": all_vehicles, "one-vehicle": one_vehicle, "calibration": calibration, "size-speed": size_speed,
    "modules": modules, "adjacency": adjacency, "layers": layers, "gru-hidden": gru_hidden, "location": location,
    "robustness": robustness, "qualitative": qualitative,
}


def paper(r: Runner) -> dict:
    out = {}
    for name, fn in EXPERIMENTS.items():
        r.log(f"experiment {name}")
        out[name] = fn(r)
    cfg = json.loads((r.out / "config.json").read_text())
    s = cfg["data_summary"]
    lines = ["# GSTCN: the paper's experiments reproduced", "",
             f"Data: `{cfg['data']}` ({s.get('scenes')} scenes; test split: {cfg['test_scenes']} scenes). "
             f"Preset: {r.preset.name} ({r.preset.train.epochs} epochs, {r.preset.train.optimizer}, batch "
             f"{r.preset.train.batch_size}; seeds {list(r.preset.seeds)} for the main models, "
             f"{list(r.preset.ablation_seeds)} for the variants). "
             f"Machine: {cfg['machine'].get('gpu', cfg['machine']['cpu'])}, "
             f"torch {cfg['machine']['torch']}. gstcn {cfg['gstcn_version']}. Command: `{cfg['command']}`.", "",
             "Every measured number is computed by this package on the same test scenes; columns marked "
             "'paper, quoted' are the paper's NGSIM numbers. Config and data summary: config.json.", ""]
    for name in EXPERIMENTS:
        lines += [(r.out / f"{name}.md").read_text(), ""]
        for png in sorted(r.out.glob(f"{name}*.png")):
            if name not in ("qualitative", "calibration"):  # (those embed their figures)
                lines.append(f"![{png.stem}]({png.name})")
        lines.append("")
    tables.write_text(r.out / "index.md", "\n".join(lines))
    return out


ALL = {**EXPERIMENTS, "paper": paper}


def run_experiment(name: str, data, out, preset: str = "quick", epochs: int | None = None,
                   progress: bool = False, extra_data=()) -> dict:
    if name not in ALL:
        raise ValueError(f"unknown experiment {name!r}; choose from {', '.join(ALL)}")
    r = Runner(data, out, preset, epochs, progress, extra_data=extra_data)
    return ALL[name](r)
