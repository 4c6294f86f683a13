"""Benchmarks (``gstcn bench ...``; the verbs are in ``cli/bench.py``): speed and memory are checked here,
never by timed tests.

  data.py     rows/s of the NGSIM reader and of the whole preparation
  infer.py    inference time per scene and per vehicle, every path and baseline side by side, compute floor
  profile.py  where one forward pass spends its time, per operator
  train.py    training throughput (scenes/s) of each model against the data loader's rate
  common.py   timing and peak-memory helpers they share
"""
