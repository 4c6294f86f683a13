"""Evaluate predictors (GSTCN, the baselines, the CV Kalman filter) on the same test scenes; tables as
text/JSON/CSV through ``evaluation/tables.py``."""
from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import torch

from .. import gaussian
from ..data.batching import scene_loader
from ..data.scenes import SceneDataset
from ..errors import ConfigError
from ..spec import LANE_WIDTH
from . import tables
from .adaptive import AdaptSpread, PendingErrors, stream_moments
from .crossfit import CrossFitted
from .intervals import REPLICATES, BlockSums, Bootstrap, paired_ratios
from .metrics import COVERAGE_LEVELS, RELIABILITY_LEVELS, TrajectoryMetrics, best_of_k, cv_residual_1s
from .mixture import MixtureMetrics, best_of_k_mixture, modes_of


def _predictions(model, ds: SceneDataset, indices, batch_size: int, transform, adapt: AdaptSpread | None,
                 seed: int, log: dict):
    """(batch, params [B, N, F, 5] float64, dof [F] or None) for the scenes ``indices``: the model's own, or
    with ``adapt`` the scenes in time order, each moment's spread from the errors seen before it."""
    if isinstance(model, CrossFitted):  # each scene from the member that did not train on it
        if adapt is not None:
            raise ConfigError("--adapt-spread streams one predictor's scenes in time order; a cross-fitted predictor "
                              "is several")
        for member, sub in model.parts(indices):
            yield from _predictions(member, ds, sub, batch_size, transform, None, seed, log)
        return
    if adapt is None:  # dof: a Student-t predictor's per step [F] (or per vehicle and step), None for Gaussians
        for b in scene_loader(ds, indices, batch_size, transform=transform):
            p, dof = gaussian.predict_with_dof(model, *b.inputs)
            yield b, p.double(), None if dof is None else dof.detach().double()
        return
    if gaussian.per_vehicle_dof(model):
        raise ConfigError("--adapt-spread refits one t per step; this model predicts its degrees of freedom per "
                          "vehicle (--distribution student-t-vehicle)")
    dof = gaussian.fixed_dof(model)
    if dof is not None and gaussian.is_axes(dof):
        raise ConfigError("--adapt-spread recalibrates bivariate Gaussians and t's; this model predicts "
                          "independent-axes t's (--distribution student-t-axes)")
    adapter = adapt.adapter(ds.spec.fut_steps, seed)
    pending = PendingErrors(adapter, ds.config.step)
    adapted = 0
    for m in stream_moments(ds, indices):
        pending.release(m.rank, m.frame)
        seen = []
        for b in scene_loader(ds, m.scenes, batch_size, transform=transform):
            p = model(*b.inputs).double()
            d2 = gaussian.mahalanobis2(p, b.fut.double())  # under the model's own covariance
            ok = b.fut_mask & b.veh_mask[..., None]
            seen.append(torch.where(ok, d2, torch.full_like(d2, float("nan")))[b.veh_mask].numpy())
            pa, da = adapter.apply(p, dof)
            adapted += len(b) if adapter.ready else 0
            yield b, pa, da
        pending.put(m.rank, m.frame, np.concatenate(seen))
    log.update(adapter.record(), scenes_adapted=adapted, scenes=int(len(indices)))


def _mixture_predictions(model, ds: SceneDataset, indices, batch_size: int, transform, log: dict):
    """(batch, ``Mixture`` of the predictor's modes, None) for the scenes ``indices``."""
    modes = modes_of(model)
    if modes is None:
        raise ConfigError(f"{getattr(model, 'arch', type(model).__name__)} predicts one distribution per point: "
                          "there is no mixture to score")
    for b in scene_loader(ds, indices, batch_size, transform=transform):
        mix = modes(*b.inputs)
        log["modes"] = len(mix.params)
        yield b, mix, None


@torch.no_grad()
def evaluate_predictor(model, ds: SceneDataset, indices, k: int = 5, seed: int = 0, batch_size: int = 128,
                       transform=None, groups=None, sampler: str = "trajectory",
                       adapt: AdaptSpread | None = None, mixture: bool = False,
                       bootstrap: Bootstrap | None = None, keep_replicates: bool = False) -> dict:
    """Deterministic means and best-of-k samples (``sampler``: whole trajectories or each point on its
    own, ``gaussian.draw``), all vehicles and centre vehicle.

    ``transform`` alters the gathered scenes before batching (robustness cases); ``groups(batch)`` may
    return {name: vehicle mask [B, N]} to get the metrics of subsets of vehicles as well (under
    ``"groups"``); ``adapt``: the spread recalibrated causally as the scenes stream by in time order (what
    was used is under ``"adapt_spread"``); ``mixture``: a predictor with several modes (``mixture.modes_of``:
    CS-LSTM-M, an ensemble) scored as their mixture (its mean, NLL and highest-density regions, best of k
    drawn from it as whole trajectories; ``evaluation/mixture.py``) instead of by its single ``forward``
    distribution; ``bootstrap``: also intervals by a bootstrap over blocks of time (``evaluation/intervals.py``)
    of the means (under ``["mean"]["intervals"]``: RMSE, coverage and NLL; a mixture's RMSE alone, its regions
    not being ellipses) and of the best of k (``["best_of_K"]["intervals"]``: RMSE, from the same draws)."""
    if mixture and adapt is not None:
        raise ConfigError("--adapt-spread recalibrates one distribution per point, not a mixture of modes")
    if hasattr(model, "eval"):
        model.eval()
    from ..predict import check_spec

    for m in model.members if isinstance(model, CrossFitted) else [model]:
        check_spec(m, ds)
    spec = ds.spec
    log: dict = {}
    if mixture:  # the same loop over either kind of prediction: the metrics and the draws differ
        stream = _mixture_predictions(model, ds, indices, batch_size, transform, log)
        metrics = partial(MixtureMetrics, spec, seed=seed)  # metrics(levels)
    else:
        stream = _predictions(model, ds, indices, batch_size, transform, adapt, seed, log)
        metrics = partial(TrajectoryMetrics, spec)
    det, bok = metrics(RELIABILITY_LEVELS), TrajectoryMetrics(spec)
    gen = torch.Generator().manual_seed(seed)
    sub: dict = {}
    # per horizon, the dof of the vehicles with a true position there (those the calibration beside it scores)
    # (a cross-fitted predictor's members are of one family: crossfit.cross_fitted refuses a mix)
    members = model.members if isinstance(model, CrossFitted) else [model]
    vehicle_dof = [[] for _ in spec.horizon_steps] if gaussian.per_vehicle_dof(members[0]) else None
    sums = BlockSums(spec, bootstrap.blocks(ds)) if bootstrap is not None and bootstrap.resamples else None
    bok_sums = BlockSums(spec, sums.block_of_scene) if sums is not None and k > 0 else None
    sub_sums: dict = {}
    for b, pred, dof in stream:
        fut = b.fut.double()
        mu = pred.mean() if mixture else pred[..., :2]
        if vehicle_dof is not None:
            for acc, s in zip(vehicle_dof, spec.horizon_steps):
                acc.append(dof[..., s - 1][b.veh_mask & b.fut_mask[..., s - 1]].numpy())
        det.update(mu, fut, b.fut_mask, b.centre, pred, dof)
        if sums is not None:
            sums.update(b.scene, mu, fut, b.fut_mask, b.centre, None if mixture else pred, dof)
        if k > 0:
            draws = (best_of_k_mixture(pred, fut, b.fut_mask, k, gen) if mixture
                     else best_of_k(pred, fut, b.fut_mask, k, gen, sampler, dof))
            bok.update(draws, fut, b.fut_mask, b.centre)
            if bok_sums is not None:
                bok_sums.update(b.scene, draws, fut, b.fut_mask, b.centre)
        if groups is not None:
            for name, gm in groups(b).items():
                acc = sub.setdefault(name, metrics(COVERAGE_LEVELS))
                acc.update(mu, fut, b.fut_mask & gm[..., None], b.centre, pred, dof)
                if sums is not None:  # the group's own intervals, over the same blocks (not paired)
                    sub_sums.setdefault(name, BlockSums(spec, sums.block_of_scene)).update(
                        b.scene, mu, fut, b.fut_mask & gm[..., None], b.centre, None if mixture else pred, dof)
    out = {"mean": det.compute()}
    dof = None if vehicle_dof is not None else gaussian.fixed_dof(model)
    if mixture:
        out["mean"]["modes"] = log.get("modes", 0)
    elif vehicle_dof is not None and any(sum(map(len, a)) for a in vehicle_dof):
        # per vehicle: their median and 10th / 90th percentiles at each horizon [3, horizons] (NaN: a horizon
        # without any true position)
        q = np.stack([np.percentile(np.concatenate(a), [10, 50, 90]) if sum(map(len, a)) else np.full(3, np.nan)
                      for a in vehicle_dof], axis=1)
        out["mean"]["dof"] = q[1].tolist()
        out["mean"]["dof_per_vehicle"] = {"p10": q[0].tolist(), "median": q[1].tolist(), "p90": q[2].tolist()}
    elif dof is not None:  # the t's degrees of freedom at the horizons, beside the calibration they explain
        out["mean"]["dof"] = [dof[s - 1].tolist() for s in spec.horizon_steps]  # a pair per step with independent axes
    elif vehicle_dof is None and isinstance(model, CrossFitted) and all(gaussian.fixed_dof(m) is not None
                                                                         for m in members):
        # each fold run learned its own: {fold: dof at the horizons} (the run of fold k scored fold k's windows)
        out["mean"]["dof_per_fold"] = {str(f): [d[s - 1].tolist() for s in spec.horizon_steps]
                                       for f, d in zip(model.folds, map(gaussian.fixed_dof, members))}
    if k > 0:
        out[f"best_of_{k}"] = bok.compute()
    if groups is not None:
        out["groups"] = {name: acc.compute() for name, acc in sub.items()}
        for name, acc in sub_sums.items():
            iv = acc.intervals(bootstrap)
            if iv:
                iv.pop(REPLICATES, None)
                out["groups"][name]["intervals"] = iv
    if adapt is not None:  # beside the calibration it made (like the dof above)
        out["mean"]["adapt_spread"] = log
    for mode, acc in (("mean", sums), (f"best_of_{k}", bok_sums)):
        if acc is not None:
            out[mode]["intervals"] = iv = acc.intervals(bootstrap)
            if not keep_replicates and iv:  # kept only for ``paired_ratios``, which drops them (the report is JSON)
                iv.pop(REPLICATES, None)
    return out


def maneuver_groups(b) -> dict:
    """{maneuver: vehicle mask [B, N]}: a vehicle changes lane when its last observed future point lies more
    than half a lane (LANE_WIDTH / 2) to the side of its position at t0, else it keeps its lane (the
    vehicles whose errors the Gaussian's tails must hold, and the rest)."""
    fm = b.fut_mask
    last = (fm.cumsum(-1) == fm.sum(-1, keepdim=True)) & fm  # the last observed future point
    lat_end = (b.fut[..., 1] * last).sum(-1)
    moved = (lat_end - b.hist[:, :, -1, 1]).abs() > LANE_WIDTH / 2
    seen = b.veh_mask & fm.any(-1)
    return {"keeps lane": seen & ~moved, "changes lane": seen & moved}


def history_groups(b) -> dict:
    """{history: vehicle mask [B, N]}: observed at every history point; first seen during the history
    (entered sensor range or the crop: its earlier points are filled, its velocity partly unknown); or seen
    from the first point with gaps later (tracking dropouts)."""
    seen = b.veh_mask & b.fut_mask.any(-1)
    full = b.hist_mask.all(-1)
    entered = ~b.hist_mask[..., 0]
    return {"full history": seen & full, "entered during history": seen & entered,
            "gaps in history": seen & ~full & ~entered}


SPEED_BANDS = (5.0, 10.0, 15.0)  # m/s: congested, slow, moving, free-flowing; fixed, so that sites compare


def speed_groups(b, hz: float) -> dict:
    """{speed band: vehicle mask [B, N]}: each vehicle's speed at t0 over the last 0.4 s of its history
    (``hz`` samples per second), in the bands of ``SPEED_BANDS``; a vehicle not observed at every point of
    those 0.4 s has no speed to band by ("speed unknown": it entered during the history or has a gap).
    Where the ellipses miss with speed, a site with other speeds than the training scenes misses as a whole."""
    seen = b.veh_mask & b.fut_mask.any(-1)
    k = min(max(1, round(0.4 * hz)), b.hist.shape[2] - 1)  # history steps in 0.4 s (2 at 5 Hz, 4 at 10 Hz)
    known = b.hist_mask[..., -(k + 1):].all(-1)
    v = torch.linalg.norm(b.hist[:, :, -1] - b.hist[:, :, -1 - k], dim=-1) * hz / k
    return _bands(v, known, seen, SPEED_BANDS, "speed", "m/s")


def _bands(value, known, seen, bands, what: str, unit: str) -> dict:
    """{band name: vehicle mask}: the ``seen`` vehicles whose ``value`` is ``known``, by the band edges
    ``bands`` ("WHAT < a UNIT", "WHAT a-b UNIT", ..., "WHAT >= z UNIT"), then those it is unknown for."""
    edges = (0.0,) + tuple(bands) + (float("inf"),)
    out = {}
    for lo, hi in zip(edges[:-1], edges[1:]):
        name = f"{what} < {hi:g} {unit}" if lo == 0 else (f"{what} >= {lo:g} {unit}" if hi == float("inf")
                                                           else f"{what} {lo:g}-{hi:g} {unit}")
        out[name] = seen & known & (value >= lo) & (value < hi)
    out[f"{what} unknown"] = seen & ~known
    return out


PAST_CV_BANDS = (0.25, 0.5, 1.0)  # m: fixed, so that sites compare (US-101's median is about 0.65, MONA-East's 0.2)


def past_cv_error(b, hz: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(error [B, N], known [B, N]): how well constant velocity foresaw each vehicle 1 s ahead within its own
    history, the RMS over its history points t of |x_t - (x_{t-k} + k (x_{t-k} - x_{t-k-1}))| with k the steps
    in 1 s: the two-point CV's 1 s error, measured where the prediction can already be checked. Known for the
    vehicles observed at every history point, where the history holds at least k + 2 points."""
    k = max(1, round(hz))
    T = b.hist.shape[2]
    known = b.veh_mask & b.hist_mask.all(-1)
    if T < k + 2:
        return torch.zeros(known.shape), torch.zeros_like(known)
    err = torch.linalg.norm(cv_residual_1s(b.hist, k), dim=-1).pow(2).mean(-1).sqrt()
    return err, known


def past_cv_groups(b, hz: float) -> dict:
    """{past CV error band: vehicle mask [B, N]}: each vehicle by ``past_cv_error`` in the bands of
    ``PAST_CV_BANDS``, and those it is unknown for ("past CV error unknown": entered during the history or has a
    gap). Whether the ellipses follow how quiet and easy to extrapolate a vehicle's own track has been: a site
    with a quieter tracker than the training scenes' shows as wide ellipses in the low bands."""
    err, known = past_cv_error(b, hz)
    return _bands(err, known, b.veh_mask & b.fut_mask.any(-1), PAST_CV_BANDS, "past CV error", "m")


def _groups(by_maneuver: bool, by_history: bool, by_speed: bool = False, hz: float = 5.0,
            by_past_cv: bool = False):
    """The vehicle groups ``evaluate_predictor`` reports besides all vehicles (None: none)."""
    parts = [f for f, on in ((maneuver_groups, by_maneuver), (history_groups, by_history),
                             (lambda b: speed_groups(b, hz), by_speed),
                             (lambda b: past_cv_groups(b, hz), by_past_cv)) if on]
    if not parts:
        return None
    return lambda b: {name: m for f in parts for name, m in f(b).items()}


def evaluate_all(predictors: dict, ds: SceneDataset, split: str = "test", k: int = 5, seed: int = 0,
                 by_site: bool = False, sampler: str = "trajectory", by_maneuver: bool = False,
                 by_history: bool = False, transform=None, by_speed: bool = False,
                 adapt: AdaptSpread | None = None, by_past_cv: bool = False,
                 bootstrap: Bootstrap | None = None) -> dict:
    """Every predictor on the split's scenes; with ``by_site`` also on each site's scenes alone
    (``report["sites"][site]`` has the same layout as the report); with ``by_maneuver`` also the means'
    metrics and calibration of the vehicles that keep and that change lane (``maneuver_groups``, under
    each result's ``"groups"``); with ``by_history`` the same for the vehicles observed over the whole
    history and those first seen during it (``history_groups``); with ``by_speed`` for the vehicles of each
    speed band at t0 (``speed_groups``); with ``by_past_cv`` by how well constant velocity foresaw each
    vehicle within its own history (``past_cv_groups``). ``transform`` alters the gathered scenes
    first, for every predictor alike (e.g. ``experiments.corruption.Entering``); ``adapt``: every predictor's
    spread recalibrated causally (``AdaptSpread``; the means are the same as without); ``bootstrap``: the
    means' RMSE, coverage and NLL, the best of k's RMSE and each group's means also as intervals over
    resampled blocks of time (``Bootstrap``; ``evaluate_predictor``)."""
    idx = ds.indices(split)
    if len(idx) == 0:
        raise ValueError(f"the {split} split of this dataset is empty")
    groups = _groups(by_maneuver, by_history, by_speed, ds.spec.hz, by_past_cv)
    res = _results(predictors, ds, idx, k, seed, sampler, groups, transform, adapt, bootstrap)
    out = {"split": split, "scenes": int(len(idx)), "k": k, "sampler": sampler, "seed": seed,
           "spec": ds.spec.to_dict(), "results": res}
    if bootstrap is not None and bootstrap.resamples:
        out["bootstrap"] = bootstrap.to_dict()
    if adapt is not None:
        out["adapt_spread"] = {"method": adapt.method, "window": adapt.window, "min_points": adapt.min_points}
    if by_site:
        out["sites"] = {}
        for site in sorted(set(ds.scene_sites()[idx].tolist())):
            sidx = ds.site_indices(site, split)
            out["sites"][site] = {"split": split, "scenes": int(len(sidx)), "k": k, "sampler": sampler, "seed": seed,
                                  "results": _results(predictors, ds, sidx, k, seed, sampler, groups, transform,
                                                      adapt, bootstrap)}
    return out


def _results(predictors: dict, ds, idx, k, seed, sampler, groups, transform, adapt, bootstrap=None) -> dict:
    """{name: evaluate_predictor(...)} of every predictor; a predictor with modes (CS-LSTM-M, an ensemble)
    also as "NAME (mixture)" (not with ``adapt``, which recalibrates one distribution per point)."""
    res = {}
    for name, m in predictors.items():
        res[name] = evaluate_predictor(m, ds, idx, k, seed, sampler=sampler, groups=groups, transform=transform,
                                       adapt=adapt, bootstrap=bootstrap, keep_replicates=True)
        if adapt is None and modes_of(m) is not None:
            # its best of k draws whole trajectories only: none where the report's sampler is another
            res[f"{name} (mixture)"] = evaluate_predictor(m, ds, idx, k if sampler == "trajectory" else 0, seed,
                                                          groups=groups, transform=transform, mixture=True,
                                                          bootstrap=bootstrap, keep_replicates=True)
    if bootstrap is not None and bootstrap.resamples:
        from ..models import registry

        cvs = [registry.display(a) for a in registry.names(trained=False)]
        first = next((name for name in predictors if name not in cvs), None)  # the others against it too
        paired_ratios(res, cvs, bootstrap.level, first)
    return res


def _parts(report: dict) -> list[tuple[str, dict]]:
    """(site, report) of the whole split ("all"), then of each site where the report has them."""
    return [("all", report)] + list(report.get("sites", {}).items())


def _observed(groups: dict) -> list[tuple[str, dict]]:
    """The groups with at least one vehicle point (a group nobody fell into, e.g. no lane change in a small
    split, has no metrics: left out of the tables rather than shown as 0% coverage)."""
    return [(who, g) for who, g in groups.items() if any(v == v for v in g["rmse"])]


def table_rows(report: dict) -> list[dict]:
    """One row per (site,) model / prediction mode / vehicle set, one column per horizon."""
    rows = []
    for site, rep in _parts(report):
        rows += _rows(rep, site if "sites" in report else None)
    return rows


def prediction_label(mode: str, sampler: str | None) -> str:
    """Table label of a prediction mode: 'mean', or 'best_of_5 (trajectory samples)'."""
    return mode if mode == "mean" or not sampler else f"{mode} ({sampler} samples)"


def _rounded(v: float):
    """A table cell of a total: 3 decimals, empty where it is NaN (no point was counted)."""
    return round(v, 3) if v == v else ""


def _row(head: dict, m: dict, key: str = "rmse", totals: bool = True) -> dict:
    """One table row: ``head`` (site, model, prediction, vehicles), the RMSE ``key`` at every horizon and its
    average, and with ``totals`` ADE, FDE and NLL."""
    row = dict(head)
    for h, v in zip(m["horizons_s"], m[key]):
        row[f"rmse_{h:g}s"] = round(v, 3)
    row["rmse_avg"] = round(m[key + "_avg"], 3)
    if totals:
        row.update({k: _rounded(m[k]) for k in ("ade", "fde", "nll")})
    return row


def _rows(report: dict, site: str | None) -> list[dict]:
    rows = []
    sampler = report.get("sampler")
    for name, r in report["results"].items():
        head = ({"site": site} if site else {}) | {"model": name}
        for mode, m in r.items():
            if mode == "groups":  # the means of subsets of vehicles (e.g. those changing lane)
                rows += [_row(head | {"prediction": "mean", "vehicles": who}, g) for who, g in _observed(m)]
                continue
            label = prediction_label(mode, sampler)
            rows += [_row(head | {"prediction": label, "vehicles": who}, m, key, totals=who == "all")
                     for who, key in (("all", "rmse"), ("centre", "rmse_centre"))]
    return rows


def _coverage_rows(report: dict, levels, cells) -> list[dict]:
    """The walk both calibration tables share: per (site,) model, vehicle group and nominal level, one row for
    each (columns before, coverage at the horizons, columns after) that ``cells(metrics, level)`` gives."""
    rows = []
    grouped = any("groups" in r for _, rep in _parts(report) for r in rep["results"].values())
    for site, rep in _parts(report):
        for name, r in rep["results"].items():
            for who, m in [("all", r["mean"])] + _observed(r.get("groups", {})):
                for p in levels:
                    for before, cov, after in cells(m, p):
                        row = ({"site": site} if "sites" in report else {}) | {"model": name}
                        # with groups, how many vehicles each row stands on (true positions at the last
                        # horizon): a group of a few dozen moves by several points from sampling alone
                        row |= ({"vehicles": who, "points": m["vehicle_points_at_horizon"]} if grouped else {})
                        row |= {"nominal": f"{p:.0%}"} | before
                        for h, v in zip(m["horizons_s"], cov):
                            row[f"inside_{h:g}s"] = "-" if v != v else f"{v:.1%}"  # NaN: no point there
                        rows.append(row | after)
    return rows


def calibration_rows(report: dict, levels=COVERAGE_LEVELS) -> list[dict]:
    """Per (site,) model and nominal level: the fraction of true positions (all vehicles) inside the
    predicted ellipse at every horizon, and the NLL. A calibrated model reads the nominal level; below it
    the model is overconfident (ellipses too small), above it underconfident."""
    def cells(m, p):
        cov = m.get("coverage", {}).get(f"{p:g}")
        return [] if cov is None else [({}, cov, {"nll": _rounded(m["nll"])})]
    return _coverage_rows(report, levels, cells)


def axis_calibration_rows(report: dict, levels=COVERAGE_LEVELS) -> list[dict]:
    """Per (site,) model, nominal level and whitened axis (along; across given along): the fraction of the
    errors (all vehicles) inside that axis's own interval of the level at every horizon (``metrics.
    AxisCoverage``). Where the ellipse's coverage is off, which axis it is; where it looks right, whether an
    axis too wide and one too narrow hide each other."""
    def cells(m, p):
        return [({"axis": axis}, cov, {}) for axis, cov in m.get("coverage_axes", {}).get(f"{p:g}", {}).items()]
    return _coverage_rows(report, levels, cells)


def interval_rows(report: dict) -> list[dict]:
    """Per (site,) model: the bootstrap intervals of the means' RMSE (all vehicles, centre), coverage of the
    68% and 95% ellipses and NLL, then of its best of k's RMSE, then of each vehicle group's means (``--by-*``),
    one row per quantity, "lo-hi" at every horizon (``evaluation/intervals.py``); a ratio row of a best of k is
    over the reference's means."""
    rows = []
    for site, rep in _parts(report):
        for name, r in rep["results"].items():
            parts = [(m, "all", r[m]) for m in r if m == "mean" or m.startswith("best_of_")]
            parts += [("mean", who, g) for who, g in _observed(r.get("groups", {}))]
            for mode, who, part in parts:
                iv = part.get("intervals")
                if not iv:
                    continue
                head = (({"site": site} if "sites" in report else {})
                        | {"model": name, "prediction": prediction_label(mode, report.get("sampler")),
                           "vehicles": who, "blocks": iv["blocks"]})
                hs = part["horizons_s"]
                for what, key in (("RMSE all (m)", "rmse"), ("RMSE centre (m)", "rmse_centre")):
                    row = head | {"quantity": what}
                    row |= {f"{h:g}s": f"{lo:.2f}-{hi:.2f}" for h, (lo, hi) in zip(hs, iv[key])}
                    lo, hi = iv[key + "_avg"]
                    rows.append(row | {"avg": f"{lo:.3f}-{hi:.3f}"})
                for ref, rr in iv.get("ratio_to", {}).items():  # paired: the same draws of blocks for both
                    row = head | {"quantity": f"RMSE / {ref}" + (" means" if mode != "mean" else "")}
                    row |= {f"{h:g}s": f"{lo:.2f}-{hi:.2f}" for h, (lo, hi) in zip(hs, rr["rmse"])}
                    rows.append(row | {"avg": f"{rr['rmse_avg'][0]:.3f}-{rr['rmse_avg'][1]:.3f}"})
                for p, band in iv.get("coverage", {}).items():
                    row = head | {"quantity": f"{float(p):.0%} ellipse holds"}
                    rows.append(row | {f"{h:g}s": f"{100 * lo:.1f}-{100 * hi:.1f}%" for h, (lo, hi) in zip(hs, band)}
                                | {"avg": ""})
                if "nll" in iv:
                    rows.append(head | {"quantity": "NLL"} | {f"{h:g}s": "" for h in hs}
                                | {"avg": f"{iv['nll'][0]:.3f}-{iv['nll'][1]:.3f}"})
    return rows


def fewest_blocks(report: dict) -> int | None:
    """The fewest blocks of time any of the report's intervals was resampled from (None: no intervals)."""
    n = [v["intervals"]["blocks"] for _, rep in _parts(report) for r in rep["results"].values()
         for v in r.values() if isinstance(v, dict) and v.get("intervals")]
    return min(n) if n else None


def format_intervals(report: dict) -> str:
    rows = interval_rows(report)
    return tables.markdown(rows) if rows else ""


def format_table(report: dict) -> str:
    """Markdown table: one row per model / prediction mode / vehicle set."""
    return tables.markdown(table_rows(report))


def format_calibration(report: dict) -> str:
    rows = calibration_rows(report)
    return tables.markdown(rows) if rows else ""


def format_axis_calibration(report: dict) -> str:
    rows = axis_calibration_rows(report)
    return tables.markdown(rows) if rows else ""


def write_report(report: dict, out: str | Path) -> tuple[Path, ...]:
    """OUT.json (everything), OUT.csv (RMSE table), OUT-calibration.csv, OUT-calibration-axes.csv (per
    whitened axis), OUT-intervals.csv (with a bootstrap) and the reliability figure OUT-reliability.png
    (observed against nominal coverage per model and horizon)."""
    from .figures import plot_reliability

    out = report_stem(out)

    def named(tail: str) -> Path:  # (a dot in the name is not a suffix to replace)
        return out.with_name(out.name + tail)

    paths = [tables.write_json(named(".json"), report), tables.write_csv(named(".csv"), table_rows(report))]
    iv = interval_rows(report)
    if iv:
        paths.append(tables.write_csv(named("-intervals.csv"), iv))
    cal = calibration_rows(report)
    if cal:
        paths.append(tables.write_csv(named("-calibration.csv"), cal))
        axes = axis_calibration_rows(report)
        if axes:
            paths.append(tables.write_csv(named("-calibration-axes.csv"), axes))
        paths.append(plot_reliability(report, named("-reliability.png")))
    for tail in REPORT_TAILS:  # an earlier report's file this one has not (e.g. its --bootstrap intervals) would
        if named(tail) not in paths:  # read as this report's
            named(tail).unlink(missing_ok=True)
    return tuple(paths)


REPORT_TAILS = ("-intervals.csv", "-calibration.csv", "-calibration-axes.csv", "-reliability.png")


def report_stem(out: str | Path) -> Path:
    """The name a report's files are named from: ``--out`` as given, less a .json / .csv suffix (``r.json``
    writes ``r.json``, ``r.csv``, ``r-calibration.csv``, ...; ``model.s0`` writes ``model.s0.json``, ...)."""
    out = Path(out)
    return out.with_suffix("") if out.suffix.lower() in (".json", ".csv") else out
