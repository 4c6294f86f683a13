"""`gstcn <verb>`: thin argument parsing over library functions (which the tests call too).

One module per group of verbs; each has ``register(sub)`` that adds its parsers:
  data        simulate, prepare, summary
  model       train, evaluate, predict, demo
  deploy      export, replay
  experiment  experiment (the paper's section IV)
  bench       bench data | infer | profile | train | evaluate
"""
from __future__ import annotations

import argparse
import sys

from . import bench, data, deploy, experiment, model

GROUPS = (data, model, deploy, experiment, bench)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gstcn", description="GSTCN vehicle trajectory prediction")
    sub = p.add_subparsers(dest="cmd", required=True)
    for group in GROUPS:
        group.register(sub)
    return p


# the verbs that run long enough on torch's threads for sharing the cores with another job to matter
LONG_JOBS = ("train", "evaluate", "predict", "calibrate", "experiment")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd in LONG_JOBS:
        from ..console import busy_cores_hint

        hint = busy_cores_hint()
        if hint:
            print(hint, file=sys.stderr)
    try:
        return args.fn(args) or 0
    except (ValueError, OSError, RuntimeError) as exc:  # (OSError: a file not found, not writable, a full disk)
        print(f"gstcn {args.cmd}: error: {exc}", file=sys.stderr)
        return 2

