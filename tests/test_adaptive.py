"""Causal spread adaptation (``evaluation/adaptive.py``, ``gstcn evaluate --adapt-spread``): the t fitted to two
quantiles, its coverage on draws, the time order and causality of the stream, and the evaluation path."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import random_params
from gstcn import gaussian
from gstcn.cli import main
from gstcn.errors import ConfigError
from gstcn.evaluation.adaptive import (
    DOF_BOUNDS,
    AdaptSpread,
    PendingErrors,
    SpreadAdapter,
    natural_key,
    stream_moments,
    t_by_likelihood,
    t_from_quantiles,
    t_radius2,
)
from gstcn.evaluation.evaluate import evaluate_predictor
from gstcn.evaluation.metrics import Coverage
from gstcn.models.registry import build_model
from gstcn.spec import spec_of


@pytest.mark.parametrize("scale, dof", [(1.0, 3.0), (2.5, 2.3), (0.4, 50.0), (7.0, 400.0)])
def test_the_t_of_two_quantiles_is_the_t_they_came_from(scale, dof):
    c, v = t_from_quantiles(scale * t_radius2(0.68, dof), scale * t_radius2(0.95, dof))
    assert c == pytest.approx(scale, rel=1e-8) and v == pytest.approx(dof, rel=1e-8)
    # the radius formula is the package's one (gaussian.ellipse_radius2)
    assert t_radius2(0.68, dof) == pytest.approx(float(gaussian.ellipse_radius2(0.68, torch.tensor([dof]).double())))


def test_quantiles_beyond_the_families_ends_take_its_bounds():
    g68, g95 = -2 * np.log(0.32), -2 * np.log(0.05)  # the Gaussian's radii: ratio 2.63, the lightest a t has
    c, v = t_from_quantiles(2 * g68, 2 * g95 * 0.9)  # lighter tails than any t: dof at its top, 68% matched
    assert v == DOF_BOUNDS[1] and c * t_radius2(0.68, v) == pytest.approx(2 * g68)
    c, v = t_from_quantiles(1.0, 100.0)  # heavier than dof 2.05 allows
    assert v == DOF_BOUNDS[0] and c * t_radius2(0.68, v) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        t_from_quantiles(2.0, 1.0)


def _coverage(params, truth, dof):
    cov = Coverage(params.shape[-2])
    cov.update(params, truth, torch.ones(truth.shape[:-1], dtype=torch.bool), dof)
    return cov.compute()  # [levels 68/95, F]


def test_the_adapted_spread_covers_fresh_draws_at_both_levels():
    """Truth drawn from a t (dof 3) with covariances 10x those a model predicts: the model's own ellipses
    hold far too few; once the windows are full, the adapted t holds 68% and 95% of new draws."""
    n, f = 20000, 3
    true = random_params(n * f, seed=4).view(n, f, 5)
    true_dof = torch.full((f,), 3.0, dtype=torch.float64)
    pred = true.clone()
    pred[..., 2:4] /= 10 ** 0.5  # overconfident
    gen = torch.Generator().manual_seed(0)
    truth = gaussian.sample(true, 1, gen, true_dof)[0]
    fresh = gaussian.sample(true, 1, gen, true_dof)[0]
    own = _coverage(pred, fresh, None)
    assert (own[0] < 0.5).all()  # the model's Gaussian misses the 68% by far
    ad = SpreadAdapter(f, window=n, min_points=100)
    assert ad.apply(pred, None)[1] is None  # nothing seen yet: the model's own distribution
    d2 = gaussian.mahalanobis2(pred, truth).numpy()
    for s in range(f):
        ad.add(s, d2[:, s])
    p, dof = ad.apply(pred, None)
    assert torch.equal(p[..., :2], pred[..., :2]) and torch.equal(p[..., 4], pred[..., 4])  # means, rho kept
    c, v = ad.fit()
    for level in (0.68, 0.95):  # its ellipses are the true ones (its scale and dof alone trade off)
        np.testing.assert_allclose(c * np.array([t_radius2(level, x) for x in v]), 10 * t_radius2(level, 3.0),
                                   rtol=0.15)
    got = _coverage(p, fresh, dof)
    np.testing.assert_allclose(got[0], 0.68, atol=0.025)
    np.testing.assert_allclose(got[1], 0.95, atol=0.015)


def test_a_full_window_keeps_the_latest_points_and_is_refitted():
    ad = SpreadAdapter(1, window=300, min_points=300)
    ad.add(0, np.full(300, 1.0))
    assert ad.ready and ad.fit()[1][0] == DOF_BOUNDS[1]  # all equal: no tail at all
    ad.add(0, np.concatenate([np.full(200, 4.0), [np.nan] * 5]))  # NaN: no truth, not counted
    assert ad.count[0] == 300 and (ad.window_of(0) == 4.0).sum() == 200
    assert ad.fit()[0][0] > 1.0  # refitted on the new points
    with pytest.raises(ConfigError):
        SpreadAdapter(2, window=10, min_points=20)


def test_errors_enter_the_windows_only_once_their_truth_is_seen():
    ad = SpreadAdapter(3, window=10, min_points=1)
    pend = PendingErrors(ad, step=2)  # 2 frames per future step (5 Hz on 10 Hz frames)
    pend.put(0, 10, np.array([[1.0, 2.0, 3.0]]))
    pend.release(0, 11)
    assert ad.count.tolist() == [0, 0, 0]
    pend.release(0, 12)  # step 1's truth is at frame 12
    assert ad.count.tolist() == [1, 0, 0]
    pend.release(0, 15)
    assert ad.count.tolist() == [1, 1, 0]
    pend.release(1, 0)  # the stream has moved on to the next recording: all of the first has resolved
    assert ad.count.tolist() == [1, 1, 1] and not pend.items
    assert ad.window_of(2).tolist() == [3.0]


def test_the_stream_is_in_time_order_recordings_by_natural_name(tiny_data):
    _, _, ds = tiny_data
    assert sorted(["f_160_T-239", "f_80_T-159", "f_1_T-79"], key=natural_key) == ["f_1_T-79", "f_80_T-159",
                                                                                  "f_160_T-239"]
    idx = ds.indices(None)
    moments = stream_moments(ds, idx)
    keys = [(m.rank, m.frame) for m in moments]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    assert sorted(np.concatenate([m.scenes for m in moments]).tolist()) == sorted(idx.tolist())
    for m in moments:
        assert len(set(ds.sc_t0[m.scenes].tolist())) == 1


class Overconfident(torch.nn.Module):
    """The Kalman CV with its sigmas divided by 4."""

    def __init__(self, spec):
        super().__init__()
        self.cv = build_model("cv", spec=spec)
        self.spec = spec_of(self.cv)

    def forward(self, *inputs):
        p = self.cv(*inputs).clone()
        p[..., 2:4] = p[..., 2:4] / 4
        return p


def test_evaluation_with_adapted_spread_keeps_the_means_and_repairs_the_ellipses(tiny_data):
    _, _, ds = tiny_data
    model = Overconfident(ds.spec)
    idx = ds.indices(None)
    own = evaluate_predictor(model, ds, idx, k=0)
    adapt = AdaptSpread(window=800, min_points=100)
    ad = evaluate_predictor(model, ds, idx, k=5, adapt=adapt)
    assert ad["mean"]["rmse"] == pytest.approx(own["mean"]["rmse"])  # the means are the model's
    log = ad["mean"]["adapt_spread"]
    assert 0 < log["scenes_adapted"] < log["scenes"] == len(idx)  # the first moments have nothing to go on
    assert len(log["scale"]) == ds.spec.fut_steps and min(log["scale"]) > 1  # it widened every step
    def miss(r):  # the largest |coverage - nominal| over both levels and every horizon
        return max(np.abs(np.array(r["mean"]["coverage"][f"{p:g}"]) - p).max() for p in (0.68, 0.95))

    assert miss(own) > 0.2 and miss(ad) < miss(own) / 2
    assert ad["mean"]["nll"] < own["mean"]["nll"]
    assert "best_of_5" in ad


def test_independent_axes_models_are_refused(tiny_data):
    _, _, ds = tiny_data

    class Axes(Overconfident):
        def dof(self):
            return torch.full((ds.spec.fut_steps, 2), 3.0)

    with pytest.raises(ConfigError, match="independent-axes"):
        evaluate_predictor(Axes(ds.spec), ds, ds.indices("test"), k=0, adapt=AdaptSpread())


def test_evaluate_cli_adapt_spread_reports_what_it_used(tiny_data, tiny_checkpoint, tmp_path, capsys):
    _, data, _ = tiny_data
    out = tmp_path / "rep"
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", str(data), "--samples", "0",
                 "--adapt-spread", "--adapt-window", "400", "--adapt-min", "20", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Spread adapted causally" in text and "scenes with the adapted spread" in text
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["adapt_spread"] == {"method": "quantiles", "window": 400, "min_points": 20}
    assert set(rep["results"]) == {"GSTCN", "CV (Kalman)", "CV (last 2 points)"}
    assert all(r["mean"]["adapt_spread"]["window"] == 400 for r in rep["results"].values())


def _frames(seconds: float = 9.0, hz: float = 10.0):
    """(t, ids, road-frame positions) of synthetic weaving traffic at ``hz``, every vehicle in every frame."""
    from conftest import weaving_tracks

    df = weaving_tracks(seconds=seconds, per_lane=3)
    step = int(round(10 / hz))
    for f, g in df[df["frame"] % step == 0].groupby("frame"):
        yield f / 10, g["vehicle_id"].to_numpy(), g[["lon", "lat"]].to_numpy(float)


@pytest.mark.parametrize("hz", [10.0, 10 / 3])
def test_the_online_predictor_scores_each_prediction_when_its_truth_arrives(tiny_data, hz):
    """No adaptation yet (min_points above what is seen): the adapter's windows hold exactly the d2 of every
    earlier output against where its vehicle was at the step's time (at 10 Hz a frame's; at 3.3 Hz read off
    between the two frames around it, by the first frame at or after it), and nothing whose time has not
    come."""
    from gstcn.deploy.online import OnlinePredictor

    _, _, ds = tiny_data
    F, dt = ds.spec.fut_steps, ds.spec.dt
    ad = SpreadAdapter(F, window=100_000, min_points=100_000)
    pred = OnlinePredictor(Overconfident(ds.spec), adapt=ad)
    outs, where = [], {}
    for t, ids, xy in _frames(hz=hz):
        outs.append(pred.update(t, ids, xy))
        where.update({(round(t, 3), int(v)): p for v, p in zip(ids, xy)})
        assert outs[-1].dof is None  # the model's own distribution (a Gaussian) until the windows fill
    times = np.array([o.t for o in outs])

    def truth(tau, v):
        k = int(np.searchsorted(times, tau - 1e-9))  # the first frame at or after tau
        if abs(times[k] - tau) < 1e-9:
            return where[(round(times[k], 3), v)]
        a, b = where[(round(times[k - 1], 3), v)], where[(round(times[k], 3), v)]
        return a + (tau - times[k - 1]) / (times[k] - times[k - 1]) * (b - a)

    for s in range(F):
        want = []
        for o in outs:
            tau = o.t + (s + 1) * dt
            if tau <= times[-1] + 1e-9:
                for k, v in enumerate(o.ids):
                    e = truth(tau, int(v)) - o.mean[k, s]
                    want.append(e @ np.linalg.solve(o.cov[k, s], e))
        np.testing.assert_allclose(np.sort(ad.window_of(s)), np.sort(want), rtol=1e-6)
    assert ad.count[0] > ad.count[-1] > 0


def test_the_online_predictor_widens_an_overconfident_spread_once_its_windows_fill(tiny_data):
    from gstcn.deploy.online import OnlinePredictor

    _, _, ds = tiny_data
    model = Overconfident(ds.spec)
    own, adapted = OnlinePredictor(model), OnlinePredictor(model, adapt=SpreadAdapter(ds.spec.fut_steps, 400, 40))
    for t, ids, xy in _frames(hz=5.0):  # 5 Hz frames: every target time is a frame's
        a, b = own.update(t, ids, xy), adapted.update(t, ids, xy)
    np.testing.assert_allclose(b.mean, a.mean)
    assert b.dof is not None and b.dof.shape == (ds.spec.fut_steps,)
    assert (np.linalg.det(b.cov) > np.linalg.det(a.cov)).all()
    adapted.reset()  # a new sequence: the windows are kept, the pending predictions dropped
    assert adapted.adapt.ready and not adapted._made
    with pytest.raises(ConfigError, match="future steps"):
        OnlinePredictor(model, adapt=SpreadAdapter(3))


def test_replay_reports_the_ellipses_with_and_without_adaptation(tiny_data, tiny_checkpoint, capsys):
    raw, _, _ = tiny_data
    res = {}
    for flags in ([], ["--adapt-spread", "--adapt-window", "300", "--adapt-min", "30"]):
        assert main(["replay", str(raw), "--checkpoint", str(tiny_checkpoint), "--seconds", "30", *flags]) == 0
        res[bool(flags)] = json.loads(capsys.readouterr().out)
    own, ad = res[False], res[True]
    assert own["rmse_m"] == pytest.approx(ad["rmse_m"])  # the same means
    for r in (own, ad):
        assert set(r["inside_ellipse"]) == {"68%", "95%"}
        assert all(0 <= v <= 1 for lv in r["inside_ellipse"].values() for v in lv.values())
    assert "adapt_spread" not in own and ad["adapt_spread"]["window"] == 300 and "scale" in ad["adapt_spread"]
    assert ad["inside_ellipse"] != own["inside_ellipse"]


def test_the_likelihood_fit_finds_the_t_the_points_came_from():
    n = 40000
    params = random_params(n, seed=5)
    for scale, dof in ((3.0, 3.0), (0.5, 12.0)):
        true = params.clone()
        true[:, 2:4] *= scale ** 0.5
        x = gaussian.sample(true, 1, torch.Generator().manual_seed(1), torch.tensor([dof]).double())[0]
        d2 = gaussian.mahalanobis2(params, x).numpy()
        c, v = t_by_likelihood(d2)
        assert c == pytest.approx(scale, rel=0.06) and v == pytest.approx(dof, rel=0.15)
        ad = SpreadAdapter(1, window=n, min_points=10, method="likelihood")
        ad.add(0, d2)
        assert ad.fit()[0][0] == pytest.approx(c) and ad.record()["method"] == "likelihood"


def test_refit_every_keeps_the_fit_until_enough_new_points_came():
    ad = SpreadAdapter(1, window=1000, min_points=10, refit_every=50)
    ad.add(0, np.random.default_rng(0).exponential(2.0, 100))
    first = ad.fit()
    ad.add(0, np.full(40, 100.0))
    assert ad.fit() is first  # 40 new points: not yet
    ad.add(0, np.full(10, 100.0))
    assert ad.fit()[0][0] > first[0][0]  # 50: refitted, on a window with larger errors
    with pytest.raises(ConfigError, match="method"):
        SpreadAdapter(1, method="median")


def test_evaluation_uses_no_error_before_its_truth_time(tiny_data, monkeypatch):
    """At every moment of the stream the windows hold exactly the vehicle-points of earlier moments whose
    step's time has come (frame + s * step <= this moment's frame), counted from the scenes themselves."""
    import gstcn.evaluation.adaptive as adaptive

    _, _, ds = tiny_data
    held = []

    class Spy(SpreadAdapter):
        def apply(self, params, dof):
            held.append(self.count.copy())
            return super().apply(params, dof)

    monkeypatch.setattr(adaptive, "SpreadAdapter", Spy)  # what AdaptSpread.adapter makes
    idx = ds.indices(None)
    evaluate_predictor(Overconfident(ds.spec), ds, idx, k=0, batch_size=10_000,
                       adapt=AdaptSpread(window=10**6, min_points=10**6))
    moments = stream_moments(ds, idx)
    assert len(held) == len(moments) > 10  # one batch per moment
    F, step = ds.spec.fut_steps, ds.config.step
    counts = []
    for m in moments:
        g = ds.gather(m.scenes)
        counts.append((g["fut_mask"] & g["veh_mask"][..., None]).sum((0, 1)))
    for j, m in enumerate(moments):
        want = np.zeros(F, np.int64)
        for i in range(j):
            seen = (moments[i].rank < m.rank) | (moments[i].frame + (np.arange(F) + 1) * step <= m.frame)
            want += np.where(seen, counts[i], 0)
        np.testing.assert_array_equal(held[j], want)


def test_online_a_vehicle_back_as_a_new_track_is_not_scored_against_old_predictions(tiny_data):
    """String ids; one vehicle leaves for 2.5 s (more than max_gap) and its id comes back 500 m away: the
    predictions made for the old track are not scored against the new one."""
    from gstcn.deploy.online import OnlinePredictor

    _, _, ds = tiny_data
    ad = SpreadAdapter(ds.spec.fut_steps, window=100_000, min_points=100_000)
    pred = OnlinePredictor(Overconfident(ds.spec), adapt=ad)
    for t, ids, xy in _frames(hz=10.0):
        ids = np.array([f"veh-{v}" for v in ids])
        keep = ~((ids == "veh-1") & (t > 4.0) & (t < 6.5))
        xy = np.where((ids == "veh-1")[:, None] & (t >= 6.5), xy + [500.0, 0.0], xy)
        pred.update(t, ids[keep], xy[keep])
    assert ad.count[0] > 0 and ad.count[-1] > 0  # string ids are scored
    worst = max(ad.window_of(s).max() for s in range(ds.spec.fut_steps))
    assert worst < 1e4  # an error of 500 m would be d2 > 1e5 under these sigmas


def test_online_a_step_in_a_short_dropout_is_scored_when_the_vehicle_is_back(tiny_data):
    """Vehicle 1 missing from the frame at t = 5.0 s only: every earlier prediction's step due then is scored
    at 5.1 s (placed between 4.9 and 5.1 s); the only points lost are those of the prediction it was absent
    from, of its steps due by the last frame (9 s)."""
    from gstcn.deploy.online import OnlinePredictor

    _, _, ds = tiny_data
    F, dt = ds.spec.fut_steps, ds.spec.dt
    counts = {}
    for drop in (False, True):
        ad = SpreadAdapter(F, window=100_000, min_points=100_000)
        pred = OnlinePredictor(Overconfident(ds.spec), adapt=ad)
        for t, ids, xy in _frames(hz=10.0):
            keep = ~((ids == 1) & (abs(t - 5.0) < 1e-9)) if drop else np.ones(len(ids), bool)
            pred.update(t, ids[keep], xy[keep])
        counts[drop] = ad.count.copy()
    lost = np.array([5.0 + (s + 1) * dt <= 9.0 + 1e-9 for s in range(F)], np.int64)
    np.testing.assert_array_equal(counts[True], counts[False] - lost)


def test_window_quantiles_of_unequal_windows_are_numpys():
    from gstcn.evaluation.adaptive import _row_quantiles

    rng = np.random.default_rng(3)
    buf, count = rng.exponential(1.0, (4, 50)), np.array([50, 7, 1, 23])
    want = np.stack([np.quantile(buf[i, :c], (0.68, 0.95)) for i, c in enumerate(count)], 1)
    np.testing.assert_allclose(_row_quantiles(buf, count, (0.68, 0.95)), want, rtol=1e-12)
