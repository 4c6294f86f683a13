"""What GSTCN reads from the order of a scene's vehicles (a diagnostic, nothing chosen on it).

Its TDE's 3x3 kernels mix neighbouring vehicle indices, so a model trained in the canonical lane order
(by lane from left to right, front to rear within a lane) is scored here on the same scenes in other orders:

* ``as prepared``: the canonical lane order, lanes from the lanelets;
* ``longitudinal``: front to rear across lanes (``canonical_order(..., 'longitudinal')``), the order the
  online predictor used for a model trained in lane order whenever the caller gave no lanes;
* ``lanes from lat``: the lane order with every lane taken from the lateral position (3.66 m lanes, lat 0 on
  the leftmost boundary), what the lane order falls back to where lanes are unknown;
* ``lane gaps``: the lane order with an empty (padded) column at every lane boundary, so that the rearmost
  vehicle of one lane and the frontmost of the next, often 100-200 m apart, are not each other's index
  neighbours (the model was trained without such columns).

    python docs/results/vehicle-order/diag_vehicle_order.py DATA.npz[:SPLIT] [...] --checkpoints CK[,CK ...]

It first prints, per site, the lateral spread of the samples of each lane label (``lane_spread``).
"""
import argparse
import re

import numpy as np

from gstcn.data.scenes import GATHERED_PER_VEHICLE, SceneDataset, canonical_order, reorder_vehicles
from gstcn.evaluation.evaluate import evaluate_predictor
from gstcn.models.checkpoint import load_model


def at_t0(ds: SceneDataset, g: dict):
    """[B, N] lane (0 unknown), lon and lat of every vehicle at t0 (road frame, its sample there)."""
    t = g["track"].clip(min=0)
    k = (ds.sc_t0[g["scene"]][:, None] - ds.trk_start[t]) // ds.config.step
    rows = ds.trk_off[t] + k.clip(0, ds.trk_len[t] - 1)
    return ds.lane[rows].astype(np.int64), ds.pos[rows, 0], ds.pos[rows, 1]


def reordered(ds: SceneDataset, order: str, lanes: bool = True):
    def transform(g: dict) -> dict:
        lane, lon, lat = at_t0(ds, g)
        lane = lane if lanes else np.zeros_like(lane)
        vm, N = g["veh_mask"], g["veh_mask"].shape[1]
        perm = np.tile(np.arange(N), (len(vm), 1))
        for b in range(len(vm)):
            n = int(vm[b].sum())  # members first, padding last
            perm[b, :n] = canonical_order(lane[b, :n], lon[b, :n], lat[b, :n], g["track"][b, :n], order)
        return reorder_vehicles(g, perm)
    return transform


def lane_gaps(ds: SceneDataset):
    def transform(g: dict) -> dict:
        lane, _, lat = at_t0(ds, g)
        key, vm = np.where(lane > 0, lane, np.floor(lat / 3.66) + 1), g["veh_mask"]
        change = np.zeros(vm.shape, np.int64)
        change[:, 1:] = (key[:, 1:] != key[:, :-1]) & vm[:, 1:]
        col = np.arange(vm.shape[1])[None, :] + np.cumsum(change, axis=1)  # new column of every vehicle
        width = int(np.where(vm, col, 0).max()) + 1
        b, j = np.nonzero(vm)
        out = dict(g)
        for name in GATHERED_PER_VEHICLE:
            a = g[name]
            fill = -1 if name == "track" else (np.nan if a.dtype.kind == "f" else False)
            new = np.full((a.shape[0], width) + a.shape[2:], fill, a.dtype)
            new[b, col[b, j]] = a[b, j]
            out[name] = new
        out["centre"] = col[np.arange(len(col)), g["centre"]]
        return out
    return transform


def lane_spread(ds: SceneDataset) -> None:
    """Per site (recording name without its file and direction numbers) and lane label: the lateral
    position of the samples that carry it (a lane label that is a lane spans about one lane width)."""
    v = ds.valid
    names = np.array([re.sub(r"-\d+(_\d+_T-\d+)?(#\d)?$", "", r) for r in ds.recordings])
    site = names[ds.trk_rec[np.searchsorted(ds.trk_off, np.arange(len(v)), "right") - 1]]
    for s in np.unique(site[v]):
        sel = v & (site == s)
        lane, lat = ds.lane[sel].astype(int), ds.pos[sel, 1]
        agree = (lane == np.floor(lat / 3.66) + 1).mean()
        print(f"  {s}: {sel.sum()} samples, lane label = lane from lat for {100 * agree:.1f}%", flush=True)
        for k in np.unique(lane):
            q = np.percentile(lat[lane == k], [5, 50, 95])
            print(f"    lane {k}: {(lane == k).sum()} samples, lat 5 / 50 / 95% {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f} m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="+", help="DATA.npz[:SPLIT] (default split: test)")
    ap.add_argument("--checkpoints", required=True, help="comma-separated")
    a = ap.parse_args()
    for spec in a.data:
        path, _, split = spec.partition(":")
        ds = SceneDataset.load(path)
        idx = ds.indices(split or "test")
        cases = [("as prepared", None), ("longitudinal", reordered(ds, "longitudinal")),
                 ("lanes from lat", reordered(ds, "lane", lanes=False)), ("lane gaps", lane_gaps(ds))]
        print(f"{spec}: {len(idx)} scenes", flush=True)
        lane_spread(ds)
        for ck in a.checkpoints.split(","):
            m = load_model(ck)
            for name, transform in cases:
                r = evaluate_predictor(m, ds, idx, k=0, transform=transform)["mean"]
                print(f"  {ck}, {name}: RMSE {[round(v, 3) for v in r['rmse']]} avg {r['rmse_avg']:.3f}, "
                      f"centre avg {r['rmse_centre_avg']:.3f}, NLL {r['nll']:.3f}", flush=True)


if __name__ == "__main__":
    main()
