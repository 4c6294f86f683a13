"""The centre vehicle's errors and ellipse coverage with its neighbours and alone (every other vehicle
removed from the scene): does a model's use of its neighbours narrow its ellipses more than its errors,
and does it help at all on a site it never saw?

    python scripts/centre_alone_coverage.py DATA.npz CHECKPOINT[,CHECKPOINT ...] [--split test] [--by-speed]
        [--within R [R ...]] [--shuffle]

Prints, per checkpoint, the centre vehicle's RMSE at 1..5 s and the fraction of its true positions inside
the predicted 68% and 95% ellipses, for the scenes as they are and for the centre vehicle alone; with
``--within R`` also with only the neighbours within R m of it along the road at t0 (their last observed
history point); with ``--by-speed`` also its average RMSE per speed band at t0 (``evaluate.speed_groups``)
each way: in which traffic the neighbours help a model, and in which they hurt; with ``--shuffle`` also with
every scene's vehicles in a random order (the positions the same: what a model reads from the canonical
order itself, as GSTCN's TDE does, which convolves over neighbouring vehicle indices; a model that places
its neighbours by position, as CS-LSTM's grid does, predicts the same). Removed vehicles leave the
scene and the rest close up in canonical order, as a scene prepared without them would be (GSTCN's TDE
convolves over neighbouring vehicle indices)."""
import argparse

import numpy as np
import torch

from gstcn.data.scenes import SceneDataset, keep_vehicles, reorder_vehicles
from gstcn.evaluation.evaluate import evaluate_predictor, speed_groups
from gstcn.models.checkpoint import load_model


def centre_alone(g: dict) -> dict:
    """The gathered scenes with every vehicle but the centre one removed."""
    keep = np.zeros(g["veh_mask"].shape, bool)
    keep[np.arange(len(keep)), g["centre"]] = True
    return keep_vehicles(g, keep)


def within(r: float):
    """A transform keeping the centre and the vehicles within ``r`` m of it along the road at t0."""
    def transform(g: dict) -> dict:
        h, m = g["hist"][..., 0], g["hist_mask"]  # [B, N, T]
        T = m.shape[-1]
        last = T - 1 - np.argmax(m[..., ::-1], axis=-1)  # last observed history point
        lon = np.take_along_axis(h, last[..., None], -1)[..., 0]
        lon = np.where(m.any(-1), lon, np.nan)
        c = lon[np.arange(len(lon)), g["centre"]][:, None]
        keep = np.abs(lon - c) <= r
        keep[np.arange(len(keep)), g["centre"]] = True
        return keep_vehicles(g, keep)
    return transform


def shuffled(seed: int = 0):
    """A transform putting every scene's vehicles in a random order (seeded per scene), the centre index
    following."""
    def transform(g: dict) -> dict:
        n, N = g["veh_mask"].sum(1), g["veh_mask"].shape[1]
        order = np.stack([np.r_[np.random.default_rng([seed, int(s)]).permutation(int(k)), np.arange(k, N)]
                          for s, k in zip(g["scene"], n)])
        return reorder_vehicles(g, order)
    return transform


def centre_group(b) -> dict:
    m = torch.zeros_like(b.veh_mask)
    m[torch.arange(m.shape[0]), b.centre] = True
    return {"centre": m & b.veh_mask}


def centre_speed_groups(hz: float):
    """{speed band: mask of the centre vehicle when it is in that band}."""
    def groups(b) -> dict:
        centre = centre_group(b)["centre"]
        return {"centre": centre, **{band: centre & m for band, m in speed_groups(b, hz).items()}}
    return groups


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("checkpoints", help="comma-separated")
    ap.add_argument("--split", default="test")
    ap.add_argument("--by-speed", action="store_true", help="also the centre's RMSE per speed band at t0")
    ap.add_argument("--within", type=float, nargs="+", default=[], metavar="R",
                    help="also with only the neighbours within R m along the road at t0")
    ap.add_argument("--shuffle", action="store_true", help="also with every scene's vehicles in a random order")
    a = ap.parse_args()
    ds = SceneDataset.load(a.data)
    idx = ds.indices(a.split)
    for ck in a.checkpoints.split(","):
        m = load_model(ck)
        groups = centre_speed_groups(ds.spec.hz) if a.by_speed else centre_group
        cases = [("with its neighbours", None)] + [(f"neighbours within {r:g} m", within(r)) for r in a.within]
        cases += [("neighbours in a random order", shuffled())] if a.shuffle else []
        for name, transform in cases + [("alone", centre_alone)]:
            r = evaluate_predictor(m, ds, idx, k=0, transform=transform, groups=groups)["groups"]
            c = {lvl: [round(100 * v, 1) for v in r["centre"]["coverage"][lvl]] for lvl in ("0.68", "0.95")}
            print(f"{ck} on {a.data} ({a.split}, {len(idx)} centre vehicles), {name}: RMSE "
                  f"{[round(v, 2) for v in r['centre']['rmse_centre']]} m (avg {r['centre']['rmse_centre_avg']:.3f}), "
                  f"68% {c['0.68']}, 95% {c['0.95']}", flush=True)
            for band, g in r.items():
                if band != "centre":
                    print(f"  {band}: {g['vehicle_points_at_horizon']} centre vehicles at the last horizon, "
                          f"RMSE avg {g['rmse_avg']:.3f} m", flush=True)


if __name__ == "__main__":
    main()
