"""`gstcn bench data | infer | profile | train | evaluate`: speed and memory are checked here, never by timed tests."""
from __future__ import annotations

import json
import sys

from ..bench.common import write_results
from ..bench.infer import BASELINES, GSTCN_BACKENDS
from ..models import registry


def cmd_bench_data(a) -> int:
    from ..bench.data import bench_data

    print(json.dumps(bench_data(a.source, a.copies), indent=2))
    return 0


def cmd_bench_infer(a) -> int:
    from ..bench.infer import bench_infer, format_infer

    res = bench_infer(a.checkpoint, a.vehicles, a.batch, a.repeats, a.warmup, a.backends, a.baselines, a.device,
                      a.threads, progress=lambda s: print(s, file=sys.stderr, flush=True), data=a.data,
                      throughput_batches=a.throughput_batches, accuracy_scenes=a.accuracy_scenes)
    m = res["machine"]
    print(f"inference on {res['device']} ({m.get('gpu', m['cpu'])}, {m['threads']} threads, torch {m['torch']}); "
          f"{res['repeats']} timed calls after {res['warmup']} warm-up calls")
    print(format_infer(res))
    write_results(res, a.out)
    return 0


def cmd_bench_train(a) -> int:
    from ..bench.train import bench_train, format_train

    res = bench_train(a.models, a.batch, a.vehicles, a.steps, data=a.data, threads=a.threads)
    print(f"training steps on {res['machine']['cpu']} ({res['machine']['threads']} threads)")
    print(format_train(res))
    write_results(res, a.out)
    return 0


def cmd_bench_evaluate(a) -> int:
    from ..bench.evaluate import bench_evaluate, format_evaluate
    from ..data.scenes import SceneDataset
    from .model import report_predictors, scoring_checks

    ds = scoring_checks(SceneDataset.load(a.data), a)  # --split all scores what `gstcn evaluate` would
    res = bench_evaluate(report_predictors(a.checkpoint, ds.spec, a.no_cv), ds, a.split, a.scenes, a.samples,
                         a.by_history, a.threads)
    res["data"] = str(a.data)
    m = res["machine"]
    print(f"gstcn evaluate on the first {res['rows'][0]['scenes']} {a.split} scenes of {a.data} "
          f"({m['cpu']}, {m['threads']} threads; best of {a.samples}" + (", by history" if a.by_history else "")
          + ")")
    print(format_evaluate(res))
    write_results(res, a.out)
    return 0


def register(sub) -> None:
    s = sub.add_parser("bench", help="benchmarks (speed targets are checked here, never by timed tests)")
    bsub = s.add_subparsers(dest="bench", required=True)
    b = bsub.add_parser("data", help="rows/s of the NGSIM reader and of `prepare` on a large tiled file")
    b.add_argument("source", help="an NGSIM file to tile, e.g. one from `gstcn simulate`")
    b.add_argument("--copies", type=int, default=10)
    b.set_defaults(fn=cmd_bench_data)
    b = bsub.add_parser("infer", help="inference time per scene / vehicle: GSTCN paths and baselines")
    b.add_argument("--checkpoint", help="a trained model (timing does not depend on the weights)")
    b.add_argument("--vehicles", type=int, nargs="+", default=[10, 30, 60, 120, 240])
    b.add_argument("--batch", type=int, nargs="+", default=[1, 16], help="scenes per call (1: the online case)")
    b.add_argument("--repeats", type=int, default=30)
    b.add_argument("--warmup", type=int, default=5)
    b.add_argument("--backends", nargs="+", default=list(GSTCN_BACKENDS), choices=list(GSTCN_BACKENDS))
    b.add_argument("--baselines", nargs="*", default=["vlstm", "cslstm"], choices=list(BASELINES))
    b.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    b.add_argument("--threads", type=int, help="torch / onnxruntime intra-op threads (default: all cores)")
    b.add_argument("--data", help="prepared real scenes: int8 calibration (train split), every path's accuracy "
                                  "against fp32 eager and the throughput mode (test split)")
    b.add_argument("--throughput-batches", type=int, nargs="+", default=[1, 16, 64],
                   help="scenes per call in the throughput mode (with --data)")
    b.add_argument("--accuracy-scenes", type=int, help="test scenes for the accuracy table (default: all)")
    b.add_argument("--out", help="write the results as JSON")
    b.set_defaults(fn=cmd_bench_infer)
    b = bsub.add_parser("profile", help="where GSTCN's inference time goes, per operator (eager, onnxruntime)")
    b.add_argument("--vehicles", type=int, default=120)
    b.add_argument("--batch", type=int, default=1)
    b.add_argument("--calls", type=int, default=20)
    b.add_argument("--threads", type=int)
    b.add_argument("--out")
    b.set_defaults(fn=cmd_bench_profile)
    b = bsub.add_parser("train", help="training scenes/s per model against the data loader's scenes/s")
    b.add_argument("--models", nargs="+", default=registry.names(trained=True), choices=registry.names(trained=True))
    b.add_argument("--batch", type=int, default=32)
    b.add_argument("--vehicles", type=int, default=15)
    b.add_argument("--steps", type=int, default=10)
    b.add_argument("--data", help="a prepared .npz to time the data loader on")
    b.add_argument("--threads", type=int)
    b.add_argument("--out")
    b.set_defaults(fn=cmd_bench_train)
    b = bsub.add_parser("evaluate", help="seconds of `gstcn evaluate` per 1,000 scenes per report row: forward "
                                         "passes against scoring")
    b.add_argument("--checkpoint", nargs="+", required=True)
    b.add_argument("--data", required=True)
    b.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    b.add_argument("--scenes", type=int, default=200, help="the first N scenes of the split are timed")
    b.add_argument("--samples", type=int, default=5, help="K for best-of-K, as in `gstcn evaluate`")
    b.add_argument("--by-history", action="store_true", help="also score the history groups, as "
                                                             "`gstcn evaluate --by-history` does")
    b.add_argument("--no-cv", action="store_true", help="leave out the constant-velocity baseline")
    b.add_argument("--threads", type=int)
    b.add_argument("--out")
    b.set_defaults(fn=cmd_bench_evaluate)




def cmd_bench_profile(a) -> int:
    from ..bench.profile import profile_operators

    res = profile_operators(a.vehicles, a.batch, a.calls, a.threads)
    print(f"GSTCN forward, {res['vehicles']} vehicles, batch {res['batch']}, ms per call by operator "
          f"(self time, top 12):")
    for name in ("eager_ms", "onnxruntime_ms"):
        print(f"\n{name[:-3]}:")
        for k, v in res[name].items():
            print(f"  {k:40s} {v:8.3f}")
    print(f"\nonnxruntime kernels in total: {res['onnxruntime_total_ms']} ms per call")
    write_results(res, a.out)
    return 0
