"""Drop the scenes of a prepared dataset that hold a vehicle of other datasets (by vehicle id).

Adjacent sites recorded at the same time share vehicles: 96 of MONA-Merge's 346 vehicles drive through
MONA-East too (the same ids, the same clock, the sections side by side). Training on MONA-Merge and testing
on MONA-East as an unseen site then needs MONA-Merge without those drivers: no scored vehicle-moment is
shared either way (the sections do not overlap), but the same drivers' other moments would be.

    python scripts/drop_shared_vehicles.py runs/merge.npz runs/mona-east-a.npz:C-DEU_MONAEast \
        runs/mona-east-b.npz:C-DEU_MONAEast --out runs/merge-no-east.npz

``PATH:SITE`` takes the vehicles of one site's scenes only (every scene of PATH otherwise), those left out
of every split at time-block boundaries included. The ids compared
are the datasets' own (``trk_vid``), so this is only meaningful between datasets that number vehicles alike
(the files of one recording campaign, e.g. MONA's sites).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from gstcn.data.scenes import SceneDataset


def vehicles_of(path: str) -> np.ndarray:
    name, _, site = path.rpartition(":")
    if not name or Path(path).exists():  # no site given, or a path that itself holds a colon
        name, site = path, ""
    ds = SceneDataset.load(name)
    # every scene, those left out at time-block boundaries too: their drivers are the other dataset's as well
    idx = ds.site_indices(site, "all") if site else ds.indices("all")
    if site and not len(idx):
        raise SystemExit(f"{name}: no scene of site {site!r} (sites: {sorted(set(ds.scene_sites()))})")
    return np.unique(ds.vehicle_ids(idx))


def drop_shared(ds: SceneDataset, vids: np.ndarray) -> tuple[SceneDataset, int]:
    """``ds`` without its scenes that hold any of the vehicle ids ``vids``, and how many were dropped."""
    hit = ds.scenes_with_vehicles(vids)
    return ds.subset(np.flatnonzero(~hit)), int(hit.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", help="the prepared dataset to thin")
    ap.add_argument("others", nargs="+", help="prepared datasets (PATH or PATH:SITE) whose vehicles go")
    ap.add_argument("--out", required=True, help="where the thinned dataset is written")
    a = ap.parse_args(argv)
    ds = SceneDataset.load(a.data)
    vids = np.unique(np.concatenate([vehicles_of(p) for p in a.others]))
    kept, dropped = drop_shared(ds, vids)
    if not len(kept):
        raise SystemExit(f"{a.data}: every scene holds one of the {len(vids)} vehicles; nothing left")
    kept.meta["dropped_shared_vehicles"] = {"of": list(a.others), "vehicles": int(len(vids)),
                                           "scenes_dropped": dropped}
    kept.save(a.out)
    shared = np.intersect1d(np.unique(ds.trk_vid), vids)
    print(f"{a.data}: {len(ds)} scenes, {len(shared)} of its {len(np.unique(ds.trk_vid))} vehicles among the "
          f"{len(vids)} of {' '.join(a.others)}; {dropped} scenes dropped, {len(kept)} kept "
          f"({int((kept.split == 0).sum())} train) -> {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
