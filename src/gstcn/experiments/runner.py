"""What every experiment shares: the report folder, presets, trained-model cache, evaluation, tables.

Report folder layout (``--out``):
  config.json            preset, data path and summary, package version, machine, command line
  data.npz               the prepared scenes (when --data was not already a prepared .npz)
  runs/<model key>/      one training run per model and seed (config, checkpoints, metrics); a model
                         already trained is reused, an interrupted one resumed, so re-running a command
                         continues where it stopped
  <experiment>.md/.csv/.json, <experiment>*.png, index.md (for `paper`)
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import __version__
from ..data.scenes import SceneDataset
from ..errors import ConfigError
from ..evaluation import tables
from ..evaluation.evaluate import evaluate_predictor
from ..models import registry
from ..models.checkpoint import load_model
from ..spec import DEFAULT_SPEC
from ..training.train import PRESET_MODEL_OPTIONS, TrainConfig, has_run, same_scenes, train
from ..training.train import PRESETS as TRAIN_PRESETS


def horizon_labels(spec=DEFAULT_SPEC) -> list[str]:
    return [f"{h:g} s" for h in spec.horizons_s]


HORIZONS = horizon_labels()  # the paper's 1..5 s (its quoted numbers are given at these)


@dataclass
class Preset:
    name: str
    train: TrainConfig
    seeds: tuple = (0,)  # GSTCN and the baselines of the main tables
    ablation_seeds: tuple = (0,)  # every other GSTCN variant
    layers: tuple = ((1, 3), (1, 5), (2, 5), (1, 7))  # (GCN layers, TDE layers)
    gru_hidden: tuple = (16, 32, 64, 100, 128)
    samples: int = 5  # K of best-of-K
    sampler: str = "trajectory"  # how best-of-K samples (gaussian.draw): whole trajectories or point by point
    bench_repeats: int = 20
    model_options: dict = field(default_factory=dict)  # {arch: config values} every model of that arch gets


PRESETS = {
    # minutes on a 2-core CPU with the shared US-101 scenes; two seeds for the main comparison
    "quick": Preset("quick", TrainConfig(epochs=15, batch_size=32, patience=0), seeds=(0, 1)),
    # the training recipe of `gstcn train --preset recipe` for every model, one seed (with --extra-data)
    "recipe": Preset("recipe", replace(TRAIN_PRESETS["recipe"]), seeds=(0,),
                     model_options=PRESET_MODEL_OPTIONS["recipe"]),
    # the paper's training recipe (SGD, lr 0.1 x0.1 every 80 epochs, 250 epochs, batch 128), three seeds,
    # the whole layer grid: for a GPU and NGSIM
    "full": Preset("full", TrainConfig(epochs=250, batch_size=128, optimizer="sgd", lr=0.1, lr_step=80,
                                       lr_gamma=0.1, patience=0), seeds=(0, 1, 2), ablation_seeds=(0, 1, 2),
                   layers=tuple((a, b) for a in (1, 2, 3) for b in (1, 3, 5, 7)), bench_repeats=50),
}


@dataclass
class Column:
    """One measured model in a table: per-seed results of one evaluation condition."""
    label: str
    results: list  # evaluate_predictor outputs, one per seed
    note: str = ""


@dataclass
class Table:
    name: str
    title: str
    columns: list = field(default_factory=list)
    quoted: dict = field(default_factory=dict)  # label -> 5 numbers (paper)
    quoted_labels: dict = field(default_factory=dict)
    text: str = ""


def summary_of(results: list, mode: str, who: str) -> dict:
    key = "rmse" if who == "all" else "rmse_centre"
    rs = [r[mode] for r in results if mode in r]
    if not rs:
        return {}
    a = np.array([r[key] for r in rs])  # [seeds, 5]
    avg = a.mean(1)
    return {"rmse": a.mean(0).tolist(), "std": a.std(0, ddof=1).tolist() if len(rs) > 1 else None,
            "avg": float(avg.mean()), "avg_std": float(avg.std(ddof=1)) if len(rs) > 1 else None,
            "seeds": len(rs), "scenes": rs[0]["scenes"],
            "points_at_horizon": rs[0]["vehicle_points_at_horizon" if who == "all" else "centre_points_at_horizon"]}


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable ({exc}); remove its folder to train that model again") from None


def _same_training(run: Path, wanted: TrainConfig, model_cfg=None, summary: dict | None = None) -> None:
    """Refuse to reuse (or resume) a model run of this report folder that was trained on other scenes than
    ``summary``'s (``data.prepare.summarize``: another --data, or its file prepared otherwise), with another
    training config (e.g. an older preset or other --epochs) or model config (a preset's model options
    changed): its results would be reported under the new one."""
    cfg = run / "config.json"
    if not cfg.exists():
        return
    saved_all = _read_json(cfg)
    # the run's --data alone: its data_summary holds the extra scenes too where it had --extra-data (and a run
    # of an earlier version with extra data recorded no summary of its --data alone: not compared)
    theirs = saved_all.get("main_data_summary") or (
        None if (saved_all.get("train") or {}).get("extra_data") else saved_all.get("data_summary"))
    if summary is not None and theirs is not None and not same_scenes(summary, theirs):
        raise ConfigError(f"{run}: trained on {saved_all.get('data')}, other scenes than this experiment's "
                          f"data; its results would be reported as this data's. Use another --out or remove that "
                          "folder")
    as_json = lambda c: json.loads(json.dumps(asdict(c)))  # tuples as lists, as config.json holds them
    # a setting the saved config lacks predates it: the run was trained with its default
    saved = {**as_json(TrainConfig()), **saved_all.get("train", {})}
    want = as_json(wanted)
    for k in ("extra_data", "keep_shared_ids_of"):  # paths, compared resolved (older runs recorded them as typed)
        saved[k], want[k] = ([str(Path(p).resolve()) for p in d[k]] for d in (saved, want))
    diff = sorted(k for k in want if saved[k] != want[k])
    if model_cfg is not None:
        saved_m = {**as_json(type(model_cfg)()), **saved_all.get("model", {})}
        want_m = as_json(model_cfg)
        diff += sorted(k for k in want_m if k in saved_m and saved_m[k] != want_m[k])
        saved, want = {**saved_m, **saved}, {**want_m, **want}
    if diff:
        raise ConfigError(f"{run}: trained with other settings than this run asks for ("
                          + ", ".join(f"{k} {saved[k]!r} -> {want[k]!r}" for k in diff)
                          + "); use another --out or remove that folder")


class Runner:
    def __init__(self, data: str | Path, out: str | Path, preset: str = "quick", epochs: int | None = None,
                 progress: bool = False, log=None, extra_data=()):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
        if epochs is not None and not epochs >= 1:
            raise ConfigError(f"--epochs {epochs!r}: a count of at least 1")
        p = PRESETS[preset]
        self.preset = replace(p, train=replace(p.train, epochs=epochs)) if epochs is not None else p
        if extra_data:  # every trained model (GSTCN and the baselines) gets the same extra training scenes
            # (resolved: the runs' configs compare them, and the same file typed from elsewhere is the same)
            self.preset = replace(self.preset, train=replace(
                self.preset.train, extra_data=tuple(str(Path(x).resolve()) for x in extra_data)))
        self.progress = progress
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        data = Path(data)
        if data.suffix == ".npz":
            self.data_path = data
            self.ds = SceneDataset.load(data)
        else:
            from ..data.prepare import prepare

            self.data_path = self.out / "data.npz"
            if self.data_path.exists():
                before = self.out / "config.json"
                was = _read_json(before).get("data_resolved") if before.exists() else None
                if was is not None and was != str(data.resolve()):
                    raise ConfigError(f"{self.data_path} was prepared from {was}, not --data {data}; its models "
                                      "and results are of that data. Use another --out or remove that folder")
                self.ds = SceneDataset.load(self.data_path)
            else:
                self.log(f"preparing {data} -> {self.data_path}")
                self.ds = prepare([data], self.data_path)
        self.test = self.ds.indices("test")
        if len(self.test) == 0 or len(self.ds.indices("train")) == 0 or len(self.ds.indices("val")) == 0:
            raise ValueError(f"{self.data_path}: experiments need non-empty train, val and test splits")
        self.spec = self.ds.spec
        self.horizons = horizon_labels(self.spec)
        self._models: dict = {}
        from ..data.prepare import summarize

        self.summary = summarize(self.ds)
        # the report's config says what its tables are of: refuse its runs of other data or training settings
        # before rewriting it, not when a model of them is first wanted
        for run in sorted(p for p in (self.out / "runs").glob("*") if (p / "config.json").exists()):
            seed = _read_json(run / "config.json").get("train", {}).get("seed", self.preset.train.seed)
            _same_training(run, replace(self.preset.train, seed=seed), summary=self.summary)
        self._write_config(data)

    def _write_config(self, data) -> None:
        from ..console import machine

        argv = list(sys.argv)
        if argv and Path(argv[0]).name == "gstcn":
            argv[0] = "gstcn"
        cfg = {"gstcn_version": __version__, "preset": asdict(self.preset), "data": str(data),
               "data_resolved": str(Path(data).resolve()), "prepared": str(self.data_path),
               "data_summary": self.summary, "test_scenes": int(len(self.test)), "machine": machine(),
               "spec": self.spec.to_dict(), "command": " ".join(argv)}
        tables.write_text(self.out / "config.json", json.dumps(cfg, indent=2, default=str))

    # ------------------------------------------------------------------ models
    @staticmethod
    def key(arch: str, seed: int, **overrides) -> str:
        parts = [arch] + [f"{k}={v}" for k, v in sorted(overrides.items())] + [f"s{seed}"]
        return "-".join(parts)

    def model(self, arch: str, seed: int = 0, **overrides):
        """Train (or reuse, or resume) one model; returns it in eval mode (untrained ones, CV, as they are)."""
        if not registry.entry(arch).trained:
            return registry.build_model(arch, registry.make_config(arch, **overrides), self.spec)
        key = self.key(arch, seed, **overrides)
        if key in self._models:
            return self._models[key]
        run = self.out / "runs" / key
        done = run / "done.json"
        cfg = registry.make_config(arch, self.spec, **{**self.preset.model_options.get(arch, {}), **overrides})
        _same_training(run, replace(self.preset.train, seed=seed), cfg, self.summary)
        if done.exists():
            # the checkpoint's name, resolved in this run folder (the report folder may have moved)
            best = run / "checkpoints" / Path(_read_json(done)["best"]).name
        else:
            t = time.perf_counter()
            self.log(f"training {key} ({self.preset.train.epochs} epochs)")
            best = train(self.data_path, run, cfg, replace(self.preset.train, seed=seed), resume=has_run(run),
                         progress=self.progress, arch=arch, dataset=self.ds)
            tables.write_json(done, {"best": Path(best).name, "seconds": round(time.perf_counter() - t, 1)})
        m = load_model(best)
        self._models[key] = m
        return m

    def evaluate(self, model, transform=None, groups=None, k: int | None = None, mixture: bool = False) -> dict:
        """``mixture``: a model with modes (CS-LSTM-M) scored as the mixture of its modes
        (``evaluate_predictor``)."""
        return evaluate_predictor(model, self.ds, self.test, self.preset.samples if k is None else k, seed=0,
                                  transform=transform, groups=groups, sampler=self.preset.sampler, mixture=mixture)

    def sampled_kind(self) -> str:
        """How the tables name the best-of-K rows, with the sampling method."""
        from ..gaussian import SAMPLERS

        return f"best of {self.preset.samples} sampled trajectories ({SAMPLERS[self.preset.sampler]})"

    def column(self, arch: str, label: str | None = None, seeds=None, transform_factory=None, groups=None,
               **overrides) -> Column:
        untrained = not registry.entry(arch).trained  # deterministic: one "seed" is all there is
        seeds = (0,) if untrained else (seeds if seeds is not None else self.preset.ablation_seeds)
        res = []
        for s in seeds:
            tf = transform_factory() if transform_factory else None
            res.append(self.evaluate(self.model(arch, s, **overrides), tf, groups))
        return Column(label or registry.display(arch), res)

    # ------------------------------------------------------------------ output
    def write(self, t: Table, modes=("mean", None), who: str = "all") -> dict:
        """Markdown + CSV + JSON of one table (``evaluation/tables.py``); rows are horizons, columns models
        (then the paper's quoted ones, where the horizons are the paper's)."""
        bok = f"best_of_{self.preset.samples}"
        modes = [m if m else bok for m in modes]
        hl = self.horizons
        quoted = t.quoted if hl == HORIZONS else {}
        md = [f"## {t.title}", ""]
        if t.text:
            md += [t.text, ""]
        csv_rows, js = [], {"name": t.name, "title": t.title, "measured": {}, "quoted": quoted}
        for mode in modes:
            sums = [(c, s) for c, s in ((c, summary_of(c.results, mode, who)) for c in t.columns) if s]
            if not sums:
                continue
            kind = "deterministic means" if mode == "mean" else self.sampled_kind()
            md += [f"**{kind}**, RMSE (m), {'all vehicles' if who == 'all' else 'centre vehicle'}", ""]
            rows = []
            for h in range(len(hl) + 1):
                row = {"horizon": hl[h] if h < len(hl) else "average"}
                for c, s in sums:
                    if h < len(hl):
                        v, sd = s["rmse"][h], s["std"][h] if s["std"] else None
                    else:
                        v, sd = s["avg"], s["avg_std"]
                    row[c.label] = f"{v:.2f}" + (f" ± {sd:.2f}" if sd is not None else "")
                for q, vals in quoted.items():
                    row[f"{q} (paper, quoted)"] = f"{(vals[h] if h < len(hl) else float(np.mean(vals))):.2f}"
                rows.append(row)
            md += [tables.markdown(rows), ""]
            for c, s in sums:
                js["measured"].setdefault(c.label, {})[mode] = s
                for h, hs in enumerate(self.spec.horizons_s):
                    csv_rows.append({"experiment": t.name, "model": c.label, "source": "measured", "prediction": mode,
                                     "vehicles": who, "horizon_s": hs, "rmse_m": round(s["rmse"][h], 4),
                                     "std_m": round(s["std"][h], 4) if s["std"] else "", "seeds": s["seeds"],
                                     "test_scenes": s["scenes"], "points_at_last_horizon": s["points_at_horizon"]})
        for q, vals in quoted.items():
            for h, hs in enumerate(self.spec.horizons_s):
                csv_rows.append({"experiment": t.name, "model": q, "source": "paper (quoted)", "prediction": "",
                                 "vehicles": who, "horizon_s": hs, "rmse_m": vals[h], "std_m": "", "seeds": "",
                                 "test_scenes": "", "points_at_last_horizon": ""})
        if t.columns:
            s0 = summary_of(t.columns[0].results, "mean", who)
            seeds = sorted({summary_of(c.results, "mean", who).get("seeds", 0) for c in t.columns})
            md.append(f"Measured on {s0.get('scenes')} test scenes ({s0.get('points_at_horizon')} "
                      f"{'vehicle' if who == 'all' else 'centre-vehicle'} points at {hl[-1]}) of "
                      f"{self.data_path.name}; seeds per model: {', '.join(map(str, seeds))} (± is the standard "
                      f"deviation over seeds); preset {self.preset.name}. Quoted columns are the paper's NGSIM "
                      f"numbers, not measured here.")
        self._save(t.name, "\n".join(md) + "\n", csv_rows, js)
        return js

    def _save(self, name: str, md: str, csv_rows: list, js: dict) -> None:
        tables.write_text(self.out / f"{name}.md", md)
        tables.write_json(self.out / f"{name}.json", js)
        if csv_rows:
            tables.write_csv(self.out / f"{name}.csv", csv_rows)
