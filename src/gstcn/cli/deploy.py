"""Deployment verbs: export, replay."""
from __future__ import annotations

import json

from .data import add_commonroad_args
from .model import adapt_settings, add_adapt_flags


def cmd_export(a) -> int:
    from ..deploy.export import (
        MEAN_TOLERANCE,
        SIGMA_TOLERANCE,
        OnnxPredictor,
        export_onnx,
        export_torchscript,
        load_torchscript,
        max_differences,
    )
    from ..models.checkpoint import load_model

    model = load_model(a.checkpoint)
    if a.format == "onnx":
        out = export_onnx(model, a.out)
        other = OnnxPredictor(out)
    else:
        out = export_torchscript(model, a.out)
        other = load_torchscript(out)
    diff, sigma = max_differences(model, other)
    ok = diff <= MEAN_TOLERANCE and sigma <= SIGMA_TOLERANCE
    print(f"wrote {out} ({model.spec.hist_steps} history / {model.spec.fut_steps} future points at "
          f"{model.spec.hz:g} Hz); largest difference from the eager model on scenes of 1-120 vehicles: of the "
          f"means {diff:.2e} m, of the sigmas {100 * sigma:.1e}% ({'within' if ok else 'OUTSIDE'} the "
          f"{MEAN_TOLERANCE:g} m / {100 * SIGMA_TOLERANCE:g}% tolerances)")
    return 0 if ok else 1


def cmd_replay(a) -> int:
    from ..deploy.export import OnnxPredictor
    from ..deploy.replay import replay
    from ..models.checkpoint import load_model
    from ..spec import spec_of

    if a.workers > 1 and not a.onnx:
        raise SystemExit("--workers splits an ONNX model's per-vehicle stage; give --onnx with it")
    if a.onnx and a.backend != "eager":
        raise SystemExit("--backend optimises a checkpoint's model; an --onnx file runs in onnxruntime as it is")
    if a.onnx:
        model = OnnxPredictor(a.onnx, workers=a.workers)
    else:
        from ..deploy.export import BACKENDS, available, optimize

        if a.backend not in BACKENDS:
            raise SystemExit(f"--backend {a.backend!r}: choose from {', '.join(BACKENDS)}")
        ok, why = available(a.backend)
        if not ok:
            raise SystemExit(f"--backend {a.backend} is not available here: {why}")
        model = optimize(load_model(a.checkpoint), a.backend, threads=a.threads)
    settings = adapt_settings(a)
    adapt = None if settings is None else settings.adapter(spec_of(model).fut_steps)
    res = replay(model, a.source, a.recording, a.seconds, a.hz, a.realtime, a.start,
                 progress=print if a.verbose else None, adapt=adapt, road_frame=a.road_frame, lanes=a.lanes,
                 neighbourhood=a.neighbourhood)
    print(json.dumps(res, indent=2))
    return 0


def register(sub) -> None:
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
    s.add_argument("--backend", default="eager",
                   help="with --checkpoint: the inference path (deploy.export.optimize: eager, torchscript, onnx, "
                        "onnx-parallel, onnx-fused, fused, fused-winograd, fused-amx, ...), e.g. fused")
    s.add_argument("--threads", type=int, help="with --backend: threads of the path (default: the core count)")
    s.add_argument("--recording", help="which recording of the file (default: the first)")
    s.add_argument("--seconds", type=float, default=30.0)
    s.add_argument("--start", type=float, help="seconds into the recording")
    s.add_argument("--hz", type=float, default=10.0,
                   help="frame rate fed to the predictor: the tracks' 10 Hz or a whole fraction (5, 2.5, ...)")
    s.add_argument("--neighbourhood", choices=["scene", "frame"], default="scene",
                   help="scene: each vehicle predicted as the centre of its own scene, as trained (default); "
                        "frame: the whole frame as one graph (one cheaper pass)")
    s.add_argument("--realtime", action="store_true", help="wait between frames as a live stack would")
    s.add_argument("--verbose", action="store_true", help="print every call's latency")
    add_commonroad_args(s)
    add_adapt_flags(s, "recalibrate the spread from the predictor's own errors as the frames resolve them "
                       "(evaluation.adaptive; README, Evaluation)")
    s.set_defaults(fn=cmd_replay)
