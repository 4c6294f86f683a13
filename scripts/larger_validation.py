"""A prepared dataset with a larger validation split: whole time blocks of the train split moved to val, the
test split unchanged (so test numbers stay comparable), still leak-free (the time split already left out
every window that crosses a block boundary, so a block moved whole shares no moment with the blocks left).

    python scripts/larger_validation.py IN.npz OUT.npz [--min-val 80]

Moves the smallest train blocks (recording group x time block, as ``assign_splits`` keys them) that bring
the validation split to at least --min-val scenes, and prints the split counts before and after."""
import argparse

import numpy as np

from gstcn.data.scenes import SceneDataset


def block_keys(ds: SceneDataset) -> np.ndarray:
    """Each scene's (recording group, time block) key, as ``assign_splits`` (method 'time') made the split."""
    cfg = ds.meta.get("split") or {}
    if cfg.get("method") != "time":
        raise SystemExit(f"the dataset was split by {cfg.get('method')!r}; this script moves time blocks")
    return ds.time_blocks(cfg["block_seconds"])[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("out")
    ap.add_argument("--min-val", type=int, default=80)
    a = ap.parse_args()
    ds = SceneDataset.load(a.data)
    split = ds.split.copy()
    keys = block_keys(ds)
    print("before: train / val / test / left out", [int((split == s).sum()) for s in (0, 1, 2, -1)])
    train_keys, counts = np.unique(keys[split == 0], return_counts=True)
    moved = []
    for k in train_keys[np.argsort(counts)]:  # smallest first, so that training loses as little as it can
        if (split == 1).sum() >= a.min_val:
            break
        block = (keys == k) & (split == 0)
        if (split == 0).sum() - block.sum() <= 0:
            break
        split[block] = 1
        moved.append(int(block.sum()))
    if (split == 1).sum() < a.min_val:
        raise SystemExit(f"cannot reach {a.min_val} validation scenes without emptying the train split")
    ds.split = split
    ds.meta["split_note"] = f"larger_validation.py: {len(moved)} train blocks ({moved} scenes) moved to val"
    ds.save(a.out)
    print("moved train blocks of", moved, "scenes to val")
    print("after: train / val / test / left out", [int((split == s).sum()) for s in (0, 1, 2, -1)])


if __name__ == "__main__":
    main()
