"""Keep one split of a prepared dataset as a file of its own (every scene marked train).

`gstcn train --extra-data` adds every scene of an extra file that is in a split (train, val and test
alike), so a fold file (`gstcn prepare --folds K --fold k`) given as extra data would train on its own test
fold. Its training split alone, as its own file, is what a fold run of an extra source trains on:

    python scripts/keep_split.py runs/merge-f2-0.npz --split train --out runs/merge-f2-0-train.npz
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from gstcn.data.scenes import SPLITS, SceneDataset


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--split", required=True, choices=SPLITS)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    ds = SceneDataset.load(a.data)
    if ds.trk_split is not None:  # --extra-data makes every track's future ground truth: the test vehicles' too
        raise SystemExit(f"{a.data}: split by vehicle (--split vehicle); its scenes hold vehicles of every split, "
                         "so no split of it can be kept apart from the others")
    idx = ds.indices(a.split)
    if not len(idx):
        raise SystemExit(f"{a.data}: its {a.split} split is empty")
    sub = ds.subset(idx)
    sub.split = np.full(len(sub), SPLITS.index("train"), sub.split.dtype)
    sub.save(a.out)
    print(f"{a.data}: {len(idx)} {a.split} scenes of {len(ds)} -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
