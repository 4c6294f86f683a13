"""Model verbs of the CLI: train, evaluate, predict, demo."""
from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path


def _model_cfg(a):
    from .models.gstcn import GSTCNConfig

    return GSTCNConfig(adjacency=a.adjacency, use_gcn=not a.no_gcn, use_tde=not a.no_tde, use_gru=not a.no_gru,
                       hidden=a.hidden, tde_layers=a.tde_layers, gcn_layers=a.gcn_layers, inputs=a.inputs,
                       output=a.output)


def _train_cfg(a):
    from .training.train import PRESETS

    cfg = replace(PRESETS[a.preset])
    for k in ("epochs", "batch_size", "lr", "seed", "patience"):
        v = getattr(a, k)
        if v is not None:
            setattr(cfg, k, v)
    return cfg


def cmd_train(a) -> int:
    from .models.gstcn import count_parameters
    from .models.registry import DISPLAY, build_model, make_config
    from .training.train import train

    mcfg = _model_cfg(a) if a.model == "gstcn" else make_config(a.model)
    n = count_parameters(build_model(a.model, mcfg))
    print(f"{DISPLAY[a.model]} parameters: {n:,}" + (" (the paper reports 48.9K; README explains)"
                                                     if a.model == "gstcn" else ""), file=sys.stderr)
    best = train(a.data, a.run, mcfg, _train_cfg(a), resume=a.resume, devices=a.devices,
                 accelerator=a.accelerator, strategy=a.strategy, num_nodes=a.num_nodes, max_time=a.max_time,
                 arch=a.model)
    print(f"best checkpoint: {best}")
    return 0


def _predictors(checkpoints, with_cv=True):
    from .models.cv import ConstantVelocityKF
    from .training.train import load_model

    from .models.registry import DISPLAY

    preds = {}
    for c in checkpoints:
        name = Path(c).parent.parent.name if Path(c).parent.name == "checkpoints" else Path(c).stem
        m = load_model(c)
        label = DISPLAY[getattr(m, "arch", "gstcn")]
        preds[f"{label} ({name})" if len(checkpoints) > 1 else label] = m
    if with_cv:
        preds["CV (Kalman)"] = ConstantVelocityKF()
    return preds


def cmd_evaluate(a) -> int:
    from .data.scenes import SceneDataset
    from .evaluation.evaluate import evaluate_all, format_table, write_report

    ds = SceneDataset.load(a.data)
    rep = evaluate_all(_predictors(a.checkpoint, not a.no_cv), ds, a.split, a.samples, a.seed)
    rep["data"] = str(a.data)
    print(f"RMSE in metres on {rep['scenes']} {a.split} scenes of {a.data}; best-of-{a.samples}: per vehicle the "
          f"sampled trajectory with the lowest ADE")
    print(format_table(rep))
    if a.out:
        js, cs = write_report(rep, a.out)
        print(f"wrote {js} and {cs}")
    return 0


def cmd_predict(a) -> int:
    from .data.scenes import SceneDataset
    from .predict import predict_dataset, write_predictions
    from .training.train import load_model

    ds = SceneDataset.load(a.data)
    df = predict_dataset(load_model(a.checkpoint), ds, a.split)
    out = write_predictions(df, a.out)
    print(f"wrote {len(df):,} predicted points ({df['scene'].nunique()} scenes) to {out}")
    return 0


def cmd_demo(a) -> int:
    from .demo import run_demo

    run_demo(Path(a.out), minutes=a.minutes, seed=a.seed, train_minutes=a.train_minutes)
    return 0


def add_model_args(s) -> None:
    s.add_argument("--adjacency", choices=["reciprocal", "distance", "ones"], default="reciprocal")
    s.add_argument("--no-gcn", action="store_true", help="ablation: without the graph convolution")
    s.add_argument("--no-tde", action="store_true", help="ablation: without the temporal dependency extractor")
    s.add_argument("--no-gru", action="store_true", help="ablation: without the GRU encoder-decoder")
    s.add_argument("--hidden", type=int, default=32, help="GRU hidden units")
    s.add_argument("--tde-layers", type=int, default=5)
    s.add_argument("--gcn-layers", type=int, default=1)
    s.add_argument("--inputs", choices=["displacement", "position"], default="displacement")
    s.add_argument("--output", choices=["cv_residual", "offset"], default="cv_residual")


def register(sub) -> None:
    from .bench import register as register_bench

    register_bench(sub)
    register_deploy(sub)
    register_experiment(sub)
    s = sub.add_parser("train", help="train GSTCN on a prepared dataset (Lightning; resumable)")
    s.add_argument("--data", required=True, help="prepared .npz from `gstcn prepare`")
    s.add_argument("--run", required=True, help="run folder (config, checkpoints, metrics)")
    s.add_argument("--model", choices=["gstcn", "vlstm", "cslstm", "cslstm-m"], default="gstcn",
                   help="GSTCN or a baseline (the GSTCN options below apply to gstcn only)")
    s.add_argument("--preset", choices=["default", "paper", "quick"], default="default",
                   help="paper: SGD lr 0.1 x0.1/80 epochs, 250 epochs, batch 128; default: Adam, early stopping")
    s.add_argument("--epochs", type=int)
    s.add_argument("--batch-size", type=int)
    s.add_argument("--lr", type=float)
    s.add_argument("--seed", type=int)
    s.add_argument("--patience", type=int, help="early-stopping patience in epochs (0: off)")
    s.add_argument("--resume", action="store_true", help="continue the run in --run from its last checkpoint")
    s.add_argument("--devices", default="auto", help="e.g. 1, 2, auto")
    s.add_argument("--accelerator", default="auto", help="cpu, gpu or auto")
    s.add_argument("--strategy", default="auto", help="e.g. ddp for multi-GPU / multi-process data parallel")
    s.add_argument("--num-nodes", type=int, default=1)
    s.add_argument("--max-time", help="stop after DD:HH:MM:SS (a checkpoint is kept)")
    add_model_args(s)
    s.set_defaults(fn=cmd_train)

    s = sub.add_parser("evaluate", help="RMSE table of trained checkpoints (GSTCN or baselines) against CV")
    s.add_argument("--checkpoint", nargs="+", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--split", default="test", choices=["train", "val", "test"])
    s.add_argument("--samples", type=int, default=5, help="K for best-of-K (0: means only)")
    s.add_argument("--seed", type=int, default=0, help="sampling seed")
    s.add_argument("--no-cv", action="store_true", help="leave out the constant-velocity baseline")
    s.add_argument("--out", help="write the table as OUT.json and OUT.csv")
    s.set_defaults(fn=cmd_evaluate)

    s = sub.add_parser("predict", help="predictions in the source coordinates, as CSV or Parquet")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    s.add_argument("--out", required=True, help=".csv or .parquet")
    s.set_defaults(fn=cmd_predict)

    s = sub.add_parser("demo", help="simulate, prepare, train, evaluate against CV, plot: the main job")
    s.add_argument("--out", default="demo-output", help="folder for everything the demo writes")
    s.add_argument("--minutes", type=float, default=6.0, help="simulated minutes recorded")
    s.add_argument("--train-minutes", type=float, default=6.0, help="training time budget")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=cmd_demo)




def cmd_export(a) -> int:
    from .deploy.export import (MEAN_TOLERANCE, OnnxPredictor, export_onnx, export_torchscript,
                                load_torchscript, max_mean_difference)
    from .training.train import load_model

    model = load_model(a.checkpoint)
    if a.format == "onnx":
        out = export_onnx(model, a.out)
        other = OnnxPredictor(out)
    else:
        out = export_torchscript(model, a.out)
        other = load_torchscript(out)
    diff = max_mean_difference(model, other)
    ok = diff <= MEAN_TOLERANCE
    print(f"wrote {out}; largest difference of the means from the eager model on scenes of 1-120 vehicles: "
          f"{diff:.2e} m ({'within' if ok else 'OUTSIDE'} the {MEAN_TOLERANCE:g} m tolerance)")
    return 0 if ok else 1


def cmd_replay(a) -> int:
    import json

    from .deploy.export import OnnxPredictor
    from .deploy.replay import replay
    from .training.train import load_model

    if a.workers > 1 and not a.onnx:
        raise SystemExit("--workers splits an ONNX model's per-vehicle stage; give --onnx with it")
    model = OnnxPredictor(a.onnx, workers=a.workers) if a.onnx else load_model(a.checkpoint)
    res = replay(model, a.source, a.recording, a.seconds, a.hz, a.realtime, a.start,
                 progress=print if a.verbose else None)
    print(json.dumps(res, indent=2))
    return 0


def register_deploy(sub) -> None:
    s = sub.add_parser("export", help="export a trained model to ONNX or TorchScript, checked against eager")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--format", choices=["onnx", "torchscript"], default="onnx")
    s.add_argument("--out", required=True, help="e.g. gstcn.onnx or gstcn.pt")
    s.set_defaults(fn=cmd_export)
    s = sub.add_parser("replay", help="feed a recorded/simulated file frame by frame to the online predictor")
    s.add_argument("source", help="NGSIM file, CommonRoad file/folder, or `gstcn simulate` output")
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--checkpoint")
    g.add_argument("--onnx", help="run an exported ONNX model with onnxruntime instead")
    s.add_argument("--workers", type=int, default=1,
                   help="with --onnx: threads that share the per-vehicle stage (GRUs), e.g. the core count")
    s.add_argument("--recording", help="which recording of the file (default: the first)")
    s.add_argument("--seconds", type=float, default=30.0)
    s.add_argument("--start", type=float, help="seconds into the recording")
    s.add_argument("--hz", type=float, default=10.0, help="frame rate fed to the predictor (10 or 5)")
    s.add_argument("--realtime", action="store_true", help="wait between frames as a live stack would")
    s.add_argument("--verbose", action="store_true", help="print every call's latency")
    s.set_defaults(fn=cmd_replay)


def cmd_experiment(a) -> int:
    from .experiments.suite import run_experiment

    run_experiment(a.name, a.data, a.out, a.preset, a.epochs, progress=a.progress)
    index = Path(a.out) / ("index.md" if a.name == "paper" else f"{a.name}.md")
    print(index.read_text())
    print(f"report in {a.out} ({index.name}, CSV and JSON next to it)")
    return 0


def register_experiment(sub) -> None:
    from .experiments.suite import ALL

    s = sub.add_parser("experiment", help="the paper's experiments (tables + figures into one report folder)")
    s.add_argument("name", choices=list(ALL), help="one experiment, or `paper` for all of them")
    s.add_argument("--data", required=True, help="prepared .npz, or a source (NGSIM file, CommonRoad folder, ...)")
    s.add_argument("--out", required=True, help="report folder (re-running continues where it stopped)")
    s.add_argument("--preset", choices=["quick", "full"], default="quick",
                   help="quick: minutes on a CPU; full: the paper's training recipe and seeds (GPU)")
    s.add_argument("--epochs", type=int, help="override the preset's epochs (e.g. 1 for a smoke test)")
    s.add_argument("--progress", action="store_true", help="show Lightning's progress bars")
    s.set_defaults(fn=cmd_experiment)
