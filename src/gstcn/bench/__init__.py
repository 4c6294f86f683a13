"""`gstcn bench ...`: speed and memory are checked here, never by timed tests.

  bench data    rows/s of the NGSIM reader and of the whole preparation
  bench infer   inference time per scene and per vehicle, every path and baseline side by side
  bench train   training throughput (scenes/s) of each model against the data loader's rate
"""
from __future__ import annotations


def register(sub) -> None:
    from . import data, infer

    s = sub.add_parser("bench", help="benchmarks (speed targets are checked here, never by timed tests)")
    bsub = s.add_subparsers(dest="bench", required=True)
    data.add_parser(bsub)
    infer.add_parsers(bsub)
