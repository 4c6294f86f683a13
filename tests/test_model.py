"""GSTCN model, loss, metrics and CV baseline."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from gstcn import gaussian
from gstcn.evaluation.metrics import TrajectoryMetrics, best_of_k
from gstcn.gaussian import masked_nll
from gstcn.models.cv import ConstantVelocityKF
from gstcn.models.gstcn import GSTCN, GSTCNConfig, adjacency, count_parameters
from gstcn.spec import SceneSpec


def _pos(B=2, T=4, N=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, N, 2, generator=g, dtype=torch.float64) * 20


@pytest.mark.parametrize("kind", ["reciprocal", "distance", "ones"])
def test_adjacency_symmetric_normalised_masked(kind):
    pos = _pos()
    valid = torch.ones(2, 4, 5, dtype=torch.bool)
    valid[0, :, 4] = False  # padded vehicle
    valid[1, 2, 1] = False  # missing at one step
    a = adjacency(pos, valid, kind)
    assert torch.isfinite(a).all()
    assert torch.allclose(a, a.transpose(-1, -2))
    assert (a[0, :, 4, :] == 0).all() and (a[0, :, :, 4] == 0).all()
    assert (a[1, 2, 1, :] == 0).all()
    # symmetric normalisation: largest eigenvalue of D^-1/2 (A + I) D^-1/2 is 1 for non-negative weights
    ev = torch.linalg.eigvalsh(a[1, 0])
    assert ev.max() == pytest.approx(1.0, abs=1e-9)
    if kind == "reciprocal":  # hand check of one entry
        p = pos[1, 0]
        w = 1 / torch.cdist(p, p).clamp(min=1.0)
        w.fill_diagonal_(1.0)
        d = w.sum(1)
        assert a[1, 0, 0, 1] == pytest.approx(float(w[0, 1] / torch.sqrt(d[0] * d[1])))


def test_coincident_vehicles_give_no_inf_or_nan():
    pos = torch.zeros(1, 3, 2, 2, dtype=torch.float64)  # two vehicles at the same point
    a = adjacency(pos, torch.ones(1, 3, 2, dtype=torch.bool))
    assert torch.isfinite(a).all()
    assert a[0, 0, 0, 1] == pytest.approx(0.5)  # weight 1/min_distance = 1, degree 2
    m = GSTCN()
    out = m(torch.zeros(1, 2, 16, 2), torch.ones(1, 2, 16, dtype=torch.bool), torch.ones(1, 2, dtype=torch.bool))
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("cfg", [GSTCNConfig(), GSTCNConfig(use_gcn=False), GSTCNConfig(use_tde=False),
                                 GSTCNConfig(use_gru=False), GSTCNConfig(inputs="position", output="offset"),
                                 GSTCNConfig(inputs="both"), GSTCNConfig(observed_input=True),
                                 GSTCNConfig(hidden=64, adjacency="ones")])
def test_output_shapes_and_valid_covariances(cfg):
    m = GSTCN(cfg).eval()
    hist = torch.randn(3, 7, 16, 2) * 10
    hm = torch.rand(3, 7, 16) > 0.2
    hm[..., -1] = True
    vm = torch.ones(3, 7, dtype=torch.bool)
    vm[0, 5:] = False
    out = m(hist, hm, vm)
    assert out.shape == (3, 7, 25, 5)
    assert (out[..., 2:4] > 0).all() and (out[..., 4].abs() < 1).all()
    cov_det = out[..., 2] ** 2 * out[..., 3] ** 2 * (1 - out[..., 4] ** 2)
    assert (cov_det > 0).all()


def test_position_inputs_tell_a_neighbour_ahead_from_one_behind():
    """Displacement inputs and distance-only edge weights cannot tell whether a neighbour is ahead or behind:
    with a neighbour 15 m ahead or 15 m behind (same speed, next lane) every input and every edge weight is
    the same, so vehicle 0's prediction is too. ``inputs='both'`` adds the positions, and it changes."""
    t = torch.arange(16, dtype=torch.float32)

    def scene(gap):
        own = torch.stack([t * 2.0, torch.zeros(16)], -1)  # 10 m/s at 5 Hz
        other = torch.stack([t * 2.0 + gap, torch.full((16,), 3.66)], -1)
        seen = torch.ones(1, 2, 16, dtype=torch.bool)
        return torch.stack([own, other])[None], seen, torch.ones(1, 2, dtype=torch.bool)

    for inputs, differs in [("displacement", False), ("both", True)]:
        torch.manual_seed(0)
        m = GSTCN(GSTCNConfig(inputs=inputs)).eval()
        ahead, behind = m(*scene(15.0))[0, 0], m(*scene(-15.0))[0, 0]
        assert (not torch.allclose(ahead, behind, atol=1e-5)) == differs, inputs


def test_front_rear_graph_tells_a_neighbour_ahead_from_one_behind_with_displacement_inputs():
    """As above, the neighbour 15 m ahead or behind, with displacement inputs, here drifting across its lane
    (so that its features differ from vehicle 0's; its distances are the same either way): the paper's
    graph cannot tell the two scenes apart; ``graph='front-rear'`` can, through the graph alone (the
    model without the TDE, which would otherwise read the vehicle order)."""
    t = torch.arange(16, dtype=torch.float32)

    def scene(gap):
        own = torch.stack([t * 2.0, torch.zeros(16)], -1)
        other = torch.stack([t * 2.0 + gap, 3.66 + 0.1 * t], -1)
        seen = torch.ones(1, 2, 16, dtype=torch.bool)
        return torch.stack([own, other])[None], seen, torch.ones(1, 2, dtype=torch.bool)

    for graph, differs in [("undirected", False), ("front-rear", True)]:
        torch.manual_seed(0)
        m = GSTCN(GSTCNConfig(graph=graph, use_tde=False)).eval()
        ahead, behind = m(*scene(15.0))[0, 0], m(*scene(-15.0))[0, 0]
        assert (not torch.allclose(ahead, behind, atol=1e-5)) == differs, graph


def test_front_rear_adjacencies_are_row_means_over_each_side():
    from gstcn.models.gstcn import _weights, front_rear

    lon = torch.tensor([[[0.0, 10.0, -5.0, 20.0]]])  # one time step, four vehicles, the last one padding
    pos = torch.stack([lon, torch.zeros_like(lon)], -1)
    valid = torch.tensor([[[True, True, True, False]]])
    front, rear = front_rear(_weights(pos, valid, "reciprocal", 1.0), lon)
    f, r = front[0, 0], rear[0, 0]
    # vehicle 0: ahead of it vehicle 1 (10 m, weight 0.1) and itself (1); behind it vehicle 2 (0.2) and itself
    assert torch.allclose(f[0], torch.tensor([1 / 1.1, 0.1 / 1.1, 0.0, 0.0]))
    assert torch.allclose(r[0], torch.tensor([1 / 1.2, 0.0, 0.2 / 1.2, 0.0]))
    assert torch.allclose(f[1], torch.tensor([0.0, 1.0, 0.0, 0.0]))  # the leader: no one ahead
    assert torch.allclose(f[:3].sum(-1), torch.ones(3)) and torch.allclose(r[:3].sum(-1), torch.ones(3))
    assert (f[3] == 0).all() and (r[3] == 0).all() and (f[:, 3] == 0).all()  # padding takes no part


def test_edge_dropout_drops_pairs_in_training_only():
    from gstcn.models.gstcn import _weights, drop_edges

    torch.manual_seed(0)
    pos = torch.randn(3, 16, 9, 2) * 30
    valid = torch.ones(3, 16, 9, dtype=torch.bool)
    a = _weights(pos, valid, "reciprocal", 1.0)
    d = drop_edges(a, 0.3)
    eye = torch.eye(9, dtype=torch.bool)
    assert torch.equal(d, d.transpose(-1, -2)) and torch.equal(d[..., eye], a[..., eye])  # undirected, loops kept
    kept = (d[..., ~eye] != 0).float().mean()
    assert 0.62 < kept < 0.78 and torch.equal(d[d != 0], a[d != 0])  # ~70% of the edges, unchanged weights
    # the model: in eval mode the same as without it; in training, the graph changes from draw to draw
    hist = torch.randn(2, 7, 16, 2).cumsum(2)
    hm, vm = torch.ones(2, 7, 16, dtype=torch.bool), torch.ones(2, 7, dtype=torch.bool)
    torch.manual_seed(1)
    m = GSTCN(GSTCNConfig(edge_dropout=0.3, dropout=0.0))
    plain = GSTCN(GSTCNConfig(dropout=0.0))
    plain.load_state_dict(m.state_dict())
    with torch.no_grad():
        assert torch.equal(m.eval()(hist, hm, vm), plain.eval()(hist, hm, vm))
        m.train()
        assert not torch.allclose(m(hist, hm, vm), m(hist, hm, vm))
    with pytest.raises(ValueError, match="edge_dropout"):
        GSTCN(GSTCNConfig(edge_dropout=1.0))


def test_observed_input_tells_a_vehicle_that_just_appeared_from_a_stopped_one():
    """A vehicle seen only at t0 is filled as standing still over the history; with ``observed_input`` the
    model is told which points were observed, so the two cases can get different predictions."""
    hist = torch.zeros(1, 1, 16, 2)
    seen = torch.ones(1, 1, 16, dtype=torch.bool)
    new = torch.zeros(1, 1, 16, dtype=torch.bool)
    new[..., -1] = True
    vm = torch.ones(1, 1, dtype=torch.bool)
    for observed, differs in [(False, False), (True, True)]:
        torch.manual_seed(0)
        m = GSTCN(GSTCNConfig(observed_input=observed, use_gcn=False)).eval()
        assert (not torch.allclose(m(hist, seen, vm), m(hist, new, vm), atol=1e-6)) == differs


def test_base_velocity_of_vehicles_first_seen_late():
    """own-or-neighbours: 0.4 s velocity where the last three points were seen, 0.2 s where two, and the
    reciprocal-distance weighted mean of the known velocities where only t0 was seen; a fully observed
    scene gets exactly the predictions of base_velocity='own' (same weights)."""
    from gstcn.models.common import base_velocity

    t = torch.arange(16, dtype=torch.float64)
    hist = torch.zeros(1, 4, 16, 2, dtype=torch.float64)
    hist[0, 0, :, 0] = 2.0 * t  # 2 m per step, seen throughout
    hist[0, 1, :, 0] = 10.0 + 3.0 * t  # 3 m per step, seen at the last two points only
    hist[0, 2, :, 0] = 40.0  # seen at t0 only
    hist[0, 3, :, 0] = 7.0  # padding
    hm = torch.ones(1, 4, 16, dtype=torch.bool)
    hm[0, 1, :-2] = False
    hist[0, 1, :-2, 0] = hist[0, 1, -2, 0]  # filled as the pipeline fills it
    hm[0, 2, :-1] = False
    vm = torch.tensor([[True, True, True, False]])
    v = base_velocity(hist, hm, vm)
    assert v[0, 0].tolist() == [2.0, 0.0] and v[0, 1].tolist() == [3.0, 0.0]
    d0, d1 = 40.0 - 30.0, 40.0 - 55.0  # distances at t0 to vehicles 0 and 1
    w0, w1 = 1 / abs(d0), 1 / abs(d1)
    assert float(v[0, 2, 0]) == pytest.approx((w0 * 2.0 + w1 * 3.0) / (w0 + w1))

    torch.manual_seed(0)
    own = GSTCN(GSTCNConfig()).eval()
    mixed = GSTCN(GSTCNConfig(base_velocity="own-or-neighbours")).eval()
    mixed.load_state_dict(own.state_dict())
    x = (torch.randn(2, 5, 16, 2) * 10, torch.ones(2, 5, 16, dtype=torch.bool), torch.ones(2, 5, dtype=torch.bool))
    assert torch.allclose(own(*x), mixed(*x), atol=1e-6)
    x[1][0, 2, :-1] = False  # one vehicle first seen at t0: only its prediction changes
    a, b = own(*x), mixed(*x)
    assert not torch.allclose(a[0, 2], b[0, 2]) and torch.allclose(a[1], b[1], atol=1e-6)


def test_parameter_count_is_reported():
    assert count_parameters(GSTCN()) == 40220  # the paper reports 48.9K: README, "Model choices"


def test_padding_does_not_change_real_vehicles():
    m = GSTCN().eval()
    hist = torch.randn(1, 4, 16, 2) * 10
    hm = torch.ones(1, 4, 16, dtype=torch.bool)
    a = m(hist, hm, torch.ones(1, 4, dtype=torch.bool))
    padded = torch.cat([hist, torch.zeros(1, 3, 16, 2)], 1)
    hm2 = torch.cat([hm, torch.zeros(1, 3, 16, dtype=torch.bool)], 1)
    vm2 = torch.tensor([[True] * 4 + [False] * 3])
    b = m(padded, hm2, vm2)
    assert torch.allclose(a[0], b[0, :4], atol=1e-5)


def test_nll_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        mu = rng.normal(size=2) * 3
        sx, sy = rng.uniform(0.2, 3, size=2)
        rho = rng.uniform(-0.95, 0.95)
        y = rng.normal(size=2) * 3
        cov = [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]]
        ref = -multivariate_normal(mu, cov).logpdf(y)
        got = gaussian.nll(torch.tensor([*mu, sx, sy, rho], dtype=torch.float64), torch.tensor(y))
        assert float(got) == pytest.approx(ref, rel=1e-9)
    # extreme outputs stay finite
    bad = torch.tensor([0.0, 0.0, 1e-9, 1e-9, 1.0])
    assert torch.isfinite(gaussian.nll(bad, torch.tensor([1.0, 1.0])))


def test_masked_nll_ignores_masked_points():
    p = torch.tensor([[[0.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.0]]])
    y = torch.tensor([[[0.0, 0.0], [1e6, 1e6]]])
    m = torch.tensor([[True, False]])
    assert float(masked_nll(p, y, m)) == pytest.approx(np.log(2 * np.pi))


def test_beta_nll_weights_the_means_pull_and_keeps_each_points_best_sigma():
    """beta 0 is the masked NLL; beta 1 with round Gaussians (sigma_x = sigma_y, rho 0) gives every point's
    mean the squared error's gradient whatever its sigma (the plain NLL divides it by sigma^2); the gradient
    for a sigma is still zero at sigma = |error| (each point's optimum kept); masked points count nowhere."""
    mu = torch.zeros(4, 2, dtype=torch.float64, requires_grad=True)
    sig = torch.tensor([0.5, 1.0, 2.0, 4.0], dtype=torch.float64)
    y = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    mask = torch.tensor([True, True, True, False])

    def params(s):
        return torch.cat([mu, s[:, None], s[:, None], torch.zeros(4, 1, dtype=torch.float64)], -1)

    assert float(gaussian.beta_weighted_nll(params(sig), y, mask, 0.0)) == pytest.approx(
        float(masked_nll(params(sig), y, mask)))
    for beta, expect in ((0.0, -1 / sig ** 2), (1.0, -torch.ones(4, dtype=torch.float64))):
        mu.grad = None
        gaussian.beta_weighted_nll(params(sig), y, mask, beta).backward()
        g = mu.grad[:, 0]
        assert g[3] == 0  # masked
        ratio = g[:3] / expect[:3]  # the same factor for every point: the pull is proportional to `expect`
        assert torch.allclose(ratio, ratio[0].expand(3)), (beta, g)
    s = torch.tensor([1.0, 1.0, 1.0, 1.0], dtype=torch.float64, requires_grad=True)  # = |error| on x
    y1 = torch.tensor([[1.0, 1.0]] * 4, dtype=torch.float64)
    gaussian.beta_weighted_nll(params(s), y1, mask, 0.5).backward()
    assert torch.allclose(s.grad, torch.zeros(4, dtype=torch.float64), atol=1e-12)


def test_nll_equals_torch_multivariate_normal_and_the_covariance_is_consistent():
    g = torch.Generator().manual_seed(1)
    p = torch.cat([torch.randn(50, 2, generator=g) * 3, torch.rand(50, 2, generator=g) * 3 + 0.1,
                   torch.rand(50, 1, generator=g) * 1.9 - 0.95], -1).double()
    y = torch.randn(50, 2, generator=g).double() * 3
    d = gaussian.distribution(p)
    assert torch.allclose(gaussian.nll(p, y), -d.log_prob(y), atol=1e-10)
    L = gaussian.scale_tril(p)
    assert torch.allclose(L @ L.transpose(-1, -2), gaussian.covariance(p), atol=1e-12)
    np.testing.assert_allclose(gaussian.covariance(p.numpy()), gaussian.covariance(p).numpy(), atol=1e-12)
    assert torch.allclose(gaussian.mahalanobis2(p, y), 2 * (gaussian.nll(p, y) - d.entropy() + 1), atol=1e-9)


def test_samples_have_the_predicted_mean_and_covariance():
    p = torch.tensor([[1.0, -2.0, 2.0, 0.5, 0.6]], dtype=torch.float64)
    s = gaussian.sample(p, 200_000, torch.Generator().manual_seed(0))[:, 0]  # [k, 2]
    np.testing.assert_allclose(s.mean(0), [1.0, -2.0], atol=0.02)
    np.testing.assert_allclose(torch.cov(s.T), gaussian.covariance(p)[0], rtol=0.02, atol=0.005)  # ~4 sd


def test_coverage_by_hand():
    """Four points at Mahalanobis radius 0, 1.2, 2 and 3 of a unit Gaussian: the 68% ellipse has radius
    sqrt(-2 ln 0.32) = 1.51, the 95% one 2.45, so 2 of 4 fall inside the first and 3 of 4 inside the second."""
    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=1)
    m = TrajectoryMetrics(spec)
    params = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64).expand(1, 4, 1, 5)
    fut = torch.tensor([[0.0, 0.0], [1.2, 0.0], [0.0, 2.0], [3.0, 0.0]], dtype=torch.float64).view(1, 4, 1, 2)
    m.update(params[..., :2], fut, torch.ones(1, 4, 1, dtype=torch.bool), torch.tensor([0]), params)
    r = m.compute()
    assert r["coverage"]["0.68"] == pytest.approx([0.5]) and r["coverage"]["0.95"] == pytest.approx([0.75])



def test_a_horizon_without_true_positions_reads_nan_not_zero():
    """Two future points, the second never observed: its RMSE, coverage (ellipse and per axis) are NaN, as
    are ADE / FDE / NLL of a set with no point at all; a coverage of 0 would read as a hopelessly
    overconfident model, an FDE of 0 as a perfect one. The calibration table prints such a cell as '-'."""
    from gstcn.evaluation.evaluate import calibration_rows, table_rows

    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=2)
    params = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64).expand(1, 2, 2, 5)
    fut = torch.zeros(1, 2, 2, 2, dtype=torch.float64)
    mask = torch.tensor([[[True, False], [True, False]]])
    m = TrajectoryMetrics(spec)
    m.update(params[..., :2], fut, mask, torch.tensor([0]), params)
    r = m.compute()
    assert r["rmse"][0] == 0.0 and np.isnan(r["rmse"][1])
    for level in ("0.68", "0.95"):
        assert r["coverage"][level][0] == 1.0 and np.isnan(r["coverage"][level][1])
        for axis in r["coverage_axes"][level].values():
            assert axis[0] == 1.0 and np.isnan(axis[1])
    assert np.isnan(r["fde"]) and r["ade"] == 0.0  # FDE is the last point's, which no vehicle has
    report = {"results": {"m": {"mean": r}}, "scenes": 1}
    row = calibration_rows(report)[0]
    assert row["inside_1s"] == "100.0%" and row["inside_2s"] == "-"
    assert table_rows(report)[0]["fde"] == ""

    empty = TrajectoryMetrics(spec)
    empty.update(params[..., :2], fut, torch.zeros_like(mask), torch.tensor([0]), params)
    e = empty.compute()
    assert all(np.isnan(e[k]) for k in ("ade", "fde", "nll")) and np.isnan(e["coverage"]["0.68"]).all()


def test_a_padded_vehicles_nan_prediction_stays_out_of_every_metric():
    """A model that writes NaN for a padded vehicle (any model a user registers may) changes nothing: the
    masks select, they do not multiply (NaN * 0 is NaN). The same scores as without the padded vehicle."""
    from gstcn.evaluation.intervals import BlockSums

    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=2)
    g = torch.Generator().manual_seed(0)
    params = torch.cat([torch.randn(1, 3, 2, 2, generator=g), torch.rand(1, 3, 2, 2, generator=g) + 0.5,
                        torch.zeros(1, 3, 2, 1)], -1).double()
    fut = torch.randn(1, 3, 2, 2, generator=g).double()
    mask = torch.tensor([[[True, True], [True, True], [False, False]]])
    nan = params.clone()
    nan[0, 2] = float("nan")
    res = []
    for p in (params, nan):
        m = TrajectoryMetrics(spec)
        m.update(p[..., :2], fut, mask, torch.tensor([0]), p)
        res.append(m.compute())
        bm = BlockSums(spec, np.zeros(1, dtype=int))
        bm.update(np.array([0]), p[..., :2], fut, mask, torch.tensor([0]), p)
        assert all(np.isfinite(a).all() for k in ("se", "se_c", "nll") for a in bm.parts[k])
    for k in ("rmse", "ade", "fde", "nll"):
        assert np.allclose(res[0][k], res[1][k]) and np.isfinite(res[1][k]).all()
    assert res[0]["coverage"] == res[1]["coverage"]
    # best of k: a NaN at a masked point of a valid vehicle must not decide which sample is its best
    hole_mask = mask.clone()
    hole_mask[0, 0, 1] = False
    hole = params.clone()
    hole[0, 0, 1] = float("nan")
    ref = best_of_k(params, fut, hole_mask, 8, torch.Generator().manual_seed(1))
    got = best_of_k(hole, fut, hole_mask, 8, torch.Generator().manual_seed(1))
    assert torch.equal(got[0, :, 0], ref[0, :, 0]) and torch.isfinite(got[0, :2, 0]).all()

def test_maneuver_groups_split_lane_changers_from_lane_keepers():
    """Four vehicles: one stays in its lane, one drifts 1.5 m (less than half a lane), one ends 3.66 m to
    the side with its last two future points missing (the last observed point counts), one is padding."""
    from gstcn.data.batching import SceneBatch
    from gstcn.evaluation.evaluate import maneuver_groups

    B, N, T, F = 1, 4, 3, 4
    hist = torch.zeros(B, N, T, 2)
    hist[0, :, :, 1] = torch.tensor([0.0, 3.66, -3.66, 0.0])[:, None]  # lat at t0 (and before)
    fut = hist[:, :, -1:, :].repeat(1, 1, F, 1).clone()
    fut[0, 1, :, 1] += torch.tensor([0.5, 1.0, 1.5, 1.5])
    fut[0, 2, :, 1] += torch.tensor([1.8, 3.66, 0.0, 0.0])  # change done by point 2; points 3-4 unseen
    fut_mask = torch.ones(B, N, F, dtype=torch.bool)
    fut_mask[0, 2, 2:] = False
    veh = torch.tensor([[True, True, True, False]])
    fut_mask &= veh[..., None]
    b = SceneBatch(hist=hist, hist_mask=torch.ones(B, N, T, dtype=torch.bool), fut=fut, fut_mask=fut_mask,
                   veh_mask=veh, centre=torch.tensor([0]), origin=torch.zeros(B, 2, dtype=torch.float64),
                   track=torch.arange(N)[None], scene=torch.tensor([0]))
    g = maneuver_groups(b)
    assert g["keeps lane"].tolist() == [[True, True, False, False]]
    assert g["changes lane"].tolist() == [[False, False, True, False]]


def test_history_groups_split_vehicles_first_seen_during_the_history():
    """Vehicle 0 seen at every history point, vehicle 1 first seen at t0, vehicle 2 seen throughout but
    never in the future (not scored), vehicle 3 seen from the first point with a gap, vehicle 4 padding."""
    from gstcn.data.batching import SceneBatch
    from gstcn.evaluation.evaluate import _groups, history_groups

    B, N, T, F = 1, 5, 3, 2
    hm = torch.ones(B, N, T, dtype=torch.bool)
    hm[0, 1, :-1] = False
    hm[0, 3, 1] = False
    fm = torch.tensor([[[True, True], [True, False], [False, False], [True, True], [False, False]]])
    veh = torch.tensor([[True, True, True, True, False]])
    b = SceneBatch(hist=torch.zeros(B, N, T, 2), hist_mask=hm, fut=torch.zeros(B, N, F, 2), fut_mask=fm,
                   veh_mask=veh, centre=torch.tensor([0]), origin=torch.zeros(B, 2, dtype=torch.float64),
                   track=torch.arange(N)[None], scene=torch.tensor([0]))
    g = history_groups(b)
    assert g["full history"].tolist() == [[True, False, False, False, False]]
    assert g["entered during history"].tolist() == [[False, True, False, False, False]]
    assert g["gaps in history"].tolist() == [[False, False, False, True, False]]
    both = _groups(True, True)(b)
    assert set(both) == {"keeps lane", "changes lane", "full history", "entered during history", "gaps in history"}
    assert _groups(False, False) is None


def _history_batch(hist, hm):
    """A one-scene SceneBatch of these histories [1, N, T, 2] and masks, with a padding vehicle appended (a
    copy of the first, not real) and every real vehicle's future observed (zeros)."""
    from gstcn.data.batching import SceneBatch

    B, N, F = 1, hist.shape[1], 2
    hist = torch.cat([hist, hist[:, :1]], 1)
    hm = torch.cat([hm, hm[:, :1]], 1)
    veh = torch.tensor([[True] * N + [False]])
    return SceneBatch(hist=hist, hist_mask=hm, fut=torch.zeros(B, N + 1, F, 2),
                      fut_mask=veh[..., None].expand(B, N + 1, F), veh_mask=veh, centre=torch.tensor([0]),
                      origin=torch.zeros(B, 2, dtype=torch.float64),
                      track=torch.arange(N + 1)[None], scene=torch.tensor([0]))


def test_speed_groups_band_vehicles_by_their_speed_at_t0():
    """Five vehicles at 5 Hz moving 0.4 / 1.2 / 2.2 / 3.6 m per 0.2 s along the road (2, 6, 11, 18 m/s; one
    also 0.5 m sideways per step, 3.2 m/s in all: speed, not its along-road part) and one first seen at t0
    (no speed to band by); a sixth is padding."""
    from gstcn.evaluation.evaluate import _groups, speed_groups

    B, N, T = 1, 6, 4
    step = torch.tensor([[0.4, 0.0], [1.2, 0.0], [2.2, 0.0], [3.6, 0.0], [0.4, 0.5], [0.0, 0.0]])
    hist = step.view(1, N, 1, 2) * torch.arange(T, dtype=torch.float32).view(1, 1, T, 1)
    hm = torch.ones(B, N, T, dtype=torch.bool)
    hm[0, 5, :-1] = False
    b = _history_batch(hist, hm)
    g = {k: v[0].tolist() for k, v in speed_groups(b, hz=5.0).items()}
    assert list(g) == ["speed < 5 m/s", "speed 5-10 m/s", "speed 10-15 m/s", "speed >= 15 m/s", "speed unknown"]
    assert g["speed < 5 m/s"] == [True, False, False, False, True, False, False]
    assert g["speed 5-10 m/s"] == [False, True, False, False, False, False, False]
    assert g["speed 10-15 m/s"] == [False, False, True, False, False, False, False]
    assert g["speed >= 15 m/s"] == [False, False, False, True, False, False, False]
    assert g["speed unknown"] == [False, False, False, False, False, True, False]
    assert set(_groups(False, False, True, 5.0)(b)) == set(g)
    # the same tracks at 10 Hz are twice as fast (4, 12, 22, 36 and 6.4 m/s)
    g10 = {k: v[0].tolist()[:5] for k, v in speed_groups(b, hz=10.0).items()}
    assert g10["speed < 5 m/s"] == [True, False, False, False, False]
    assert g10["speed 5-10 m/s"] == [False, False, False, False, True]
    assert g10["speed 10-15 m/s"] == [False, True, False, False, False]
    assert g10["speed >= 15 m/s"] == [False, False, True, True, False]


def test_past_cv_groups_band_vehicles_by_how_well_cv_foresaw_their_own_history():
    """Eight history points at 5 Hz: one vehicle at constant velocity (CV foresees it exactly), three
    accelerating with x_t = c t^2, for which the two-point CV made 1 s (5 steps) earlier misses by 30 c at
    every point (c = 0.01 / 0.02 / 0.05: 0.3 / 0.6 / 1.5 m), one first seen during the history (unknown); a
    sixth is padding. At 10 Hz 1 s is 10 steps, more than the history holds: every vehicle unknown."""
    from gstcn.evaluation.evaluate import _groups, past_cv_error, past_cv_groups

    B, N, T = 1, 5, 8
    t = torch.arange(T, dtype=torch.float32)
    along = torch.stack([2.0 * t, 0.01 * t ** 2, 0.02 * t ** 2, 0.05 * t ** 2, 2.0 * t])
    hist = torch.stack([along, torch.zeros_like(along)], -1)[None]
    hist[0, 2, :, 1] = hist[0, 2, :, 0]  # one accelerating across the road as much as along it: the norm counts
    hm = torch.ones(B, N, T, dtype=torch.bool)
    hm[0, 4, :3] = False
    b = _history_batch(hist, hm)
    err, known = past_cv_error(b, hz=5.0)
    assert known[0].tolist() == [True, True, True, True, False, False]
    assert err[0, :4].tolist() == pytest.approx([0.0, 0.3, 0.6 * 2 ** 0.5, 1.5], abs=1e-4)
    g = {k: v[0].tolist() for k, v in past_cv_groups(b, hz=5.0).items()}
    assert list(g) == ["past CV error < 0.25 m", "past CV error 0.25-0.5 m", "past CV error 0.5-1 m",
                       "past CV error >= 1 m", "past CV error unknown"]
    assert g["past CV error < 0.25 m"] == [True, False, False, False, False, False]
    assert g["past CV error 0.25-0.5 m"] == [False, True, False, False, False, False]
    assert g["past CV error 0.5-1 m"] == [False, False, True, False, False, False]
    assert g["past CV error >= 1 m"] == [False, False, False, True, False, False]
    assert g["past CV error unknown"] == [False, False, False, False, True, False]
    assert set(_groups(False, False, False, 5.0, True)(b)) == set(g)
    g10 = {k: v[0].tolist() for k, v in past_cv_groups(b, hz=10.0).items()}
    assert g10["past CV error unknown"] == [True] * N + [False]
    assert not any(any(v) for k, v in g10.items() if k != "past CV error unknown")


def test_a_maneuver_group_without_vehicles_is_left_out_of_the_tables():
    """No vehicle changed lane: the tables show the lane keepers and no 'changes lane' row of zeros."""
    from gstcn.evaluation.evaluate import axis_calibration_rows, calibration_rows, table_rows

    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=1)
    full, empty = TrajectoryMetrics(spec), TrajectoryMetrics(spec)
    params = torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64).expand(1, 2, 1, 5)
    fut = torch.tensor([[0.5, 0.0], [0.0, 2.0]], dtype=torch.float64).view(1, 2, 1, 2)
    mask = torch.ones(1, 2, 1, dtype=torch.bool)
    full.update(params[..., :2], fut, mask, torch.tensor([0]), params)
    empty.update(params[..., :2], fut, mask & False, torch.tensor([0]), params)
    res = {"mean": full.compute(), "groups": {"keeps lane": full.compute(), "changes lane": empty.compute()}}
    report = {"results": {"GSTCN": res}}
    assert [r["vehicles"] for r in table_rows(report)] == ["all", "centre", "keeps lane"]
    assert {r["vehicles"] for r in calibration_rows(report)} == {"all", "keeps lane"}
    assert {r["points"] for r in calibration_rows(report)} == {2}  # the vehicles each row stands on
    # the per-axis table likewise, one row per group, level and axis: along (0.5, 0) inside 68%, across
    # (0, 2.0) outside it: half of each axis's errors at 68%, all along and half across at 95%
    axes = axis_calibration_rows(report)
    assert [(r["vehicles"], r["nominal"], r["axis"], r["inside_1s"]) for r in axes] == [
        (who, lv, ax, share) for who in ("all", "keeps lane")
        for lv, ax, share in (("68%", "along", "100.0%"), ("68%", "across", "50.0%"),
                              ("95%", "along", "100.0%"), ("95%", "across", "50.0%"))]


def test_metrics_are_the_same_updated_at_once_or_batch_by_batch():
    spec = SceneSpec(hz=5.0, hist_steps=3, fut_steps=10)
    g = torch.Generator().manual_seed(2)
    mu, fut = torch.randn(6, 4, 10, 2, generator=g), torch.randn(6, 4, 10, 2, generator=g)
    params = torch.cat([mu, torch.ones(6, 4, 10, 2), torch.zeros(6, 4, 10, 1)], -1)
    mask = torch.rand(6, 4, 10, generator=g) > 0.3
    centre = torch.tensor([0, 1, 2, 3, 0, 1])
    whole, parts = TrajectoryMetrics(spec), TrajectoryMetrics(spec)
    whole.update(mu, fut, mask, centre, params)
    for sl in (slice(0, 2), slice(2, 5), slice(5, 6)):
        parts.update(mu[sl], fut[sl], mask[sl], centre[sl], params[sl])
    a, b = whole.compute(), parts.compute()
    for k in ("rmse", "rmse_centre", "ade", "fde", "nll"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12)
    assert a["coverage"] == b["coverage"] and a["scenes"] == b["scenes"] == 6


def test_rmse_hand_computed():
    acc = TrajectoryMetrics(SceneSpec(hz=5.0, hist_steps=16, fut_steps=10))  # horizons at steps 5 and 10
    mu = torch.zeros(1, 3, 10, 2)
    fut = torch.zeros(1, 3, 10, 2)
    fut[0, 0, :, 0] = 3.0  # vehicle 0 off by 3 m
    fut[0, 1, :, 1] = 4.0  # vehicle 1 off by 4 m
    mask = torch.ones(1, 3, 10, dtype=torch.bool)
    mask[0, 2, 9] = False  # vehicle 2 (error 0) missing at 2 s
    acc.update(mu, fut, mask, centre=torch.tensor([1]))
    r = acc.compute()
    assert r["rmse"][0] == pytest.approx(np.sqrt((9 + 16 + 0) / 3))
    assert r["rmse"][1] == pytest.approx(np.sqrt((9 + 16) / 2))
    assert r["rmse_centre"] == pytest.approx([4.0, 4.0])
    assert r["ade"] == pytest.approx((3 * 10 + 4 * 10) / 29)
    assert r["fde"] == pytest.approx(3.5)


def test_best_of_k_picks_the_closest_sample():
    p = torch.zeros(1, 1, 4, 5, dtype=torch.float64)
    p[..., 2:4] = 1.0
    fut = torch.zeros(1, 1, 4, 2, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    best = best_of_k(p, fut, torch.ones(1, 1, 4, dtype=torch.bool), k=50, generator=g)
    g = torch.Generator().manual_seed(0)
    s = gaussian.sample_trajectories(p, 50, g)  # the default sampler
    ade = ((s - fut) ** 2).sum(-1).sqrt().mean(-1)[:, 0, 0]
    assert torch.allclose(best[0, 0], s[ade.argmin(), 0, 0])
    g = torch.Generator().manual_seed(0)
    best = best_of_k(p, fut, torch.ones(1, 1, 4, dtype=torch.bool), k=50, generator=g, sampler="point")
    s = gaussian.sample(p, 50, torch.Generator().manual_seed(0))
    ade = ((s - fut) ** 2).sum(-1).sqrt().mean(-1)[:, 0, 0]
    assert torch.allclose(best[0, 0], s[ade.argmin(), 0, 0])


def _trajectory_params(F: int = 6) -> torch.Tensor:
    """One vehicle, F steps: means along a curve, sigmas growing, correlation changing sign."""
    t = torch.arange(1, F + 1, dtype=torch.float64)
    return torch.stack([4 * t, 0.1 * t * t, 0.3 * t, 0.1 + 0.05 * t, torch.linspace(-0.6, 0.7, F, dtype=torch.float64)],
                       -1).view(1, 1, F, 5)


def test_trajectory_samples_keep_every_steps_mean_and_covariance():
    p = _trajectory_params()
    s = gaussian.sample_trajectories(p, 200_000, torch.Generator().manual_seed(0))[:, 0, 0]  # [k, F, 2]
    cov = gaussian.covariance(p)[0, 0]
    for t in range(p.shape[2]):
        sd = p[0, 0, t, 2:4]
        np.testing.assert_allclose(s[:, t].mean(0), p[0, 0, t, :2], atol=float(4 * sd.max() / 200_000 ** 0.5))
        np.testing.assert_allclose(torch.cov(s[:, t].T), cov[t], rtol=0.02, atol=0.002)
    # one draw per trajectory: the standardised deviations are the same at every step (correlation 1 over time),
    # where the per-point sampler's are independent
    z = (s[..., 0] - p[0, 0, :, 0]) / p[0, 0, :, 2]
    assert torch.corrcoef(z[:, [0, -1]].T)[0, 1] > 0.999
    zp = gaussian.sample(p, 20_000, torch.Generator().manual_seed(1))[:, 0, 0, :, 0]
    zp = (zp - p[0, 0, :, 0]) / p[0, 0, :, 2]
    assert abs(torch.corrcoef(zp[:, [0, -1]].T)[0, 1]) < 0.05
    with pytest.raises(ValueError, match="unknown sampler"):
        gaussian.draw(p, 2, sampler="ancestral")


@pytest.mark.parametrize("truth_sampler", ["trajectory", "point"])
def test_best_of_k_trajectory_samples_is_no_worse_than_the_mean_on_data_from_the_predicted_gaussians(truth_sampler):
    """Ground truths drawn from the predicted Gaussians (both ways): best-of-5 trajectory samples beat the means."""
    p = _trajectory_params().expand(1, 2000, -1, -1).clone()
    fut = gaussian.draw(p, 1, torch.Generator().manual_seed(2), truth_sampler)[0]
    mask = torch.ones(p.shape[:3], dtype=torch.bool)
    spec = SceneSpec(hz=1.0, hist_steps=3, fut_steps=p.shape[2])
    mean, bok = TrajectoryMetrics(spec), TrajectoryMetrics(spec)
    mean.update(p[..., :2], fut, mask, torch.tensor([0]), p)
    bok.update(best_of_k(p, fut, mask, 5, torch.Generator().manual_seed(3)), fut, mask, torch.tensor([0]))
    m, b = mean.compute(), bok.compute()
    assert b["ade"] < m["ade"] and b["rmse_avg"] < m["rmse_avg"]
    if truth_sampler == "trajectory":  # the sampler's own correlation: much better than the means
        assert b["ade"] < 0.75 * m["ade"]


def test_constant_velocity_kf_on_a_straight_line():
    t = torch.arange(16, dtype=torch.float64) * 0.2
    hist = torch.stack([10 + 20 * t, 3 - 0.5 * t], -1)[None, None]  # 20 m/s, -0.5 m/s lateral
    kf = ConstantVelocityKF(fut_steps=25, dt=0.2, meas_std=0.01)
    out = kf(hist, torch.ones(1, 1, 16, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool))
    tf = 3.0 + torch.arange(1, 26, dtype=torch.float64) * 0.2
    np.testing.assert_allclose(out[0, 0, :, 0], 10 + 20 * tf, atol=1e-2)
    np.testing.assert_allclose(out[0, 0, :, 1], 3 - 0.5 * tf, atol=1e-2)
    assert (torch.diff(out[0, 0, :, 2]) > 0).all()  # uncertainty grows with the horizon


def test_training_steps_reduce_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    m = GSTCN(GSTCNConfig(dropout=0.0))
    t = torch.arange(41, dtype=torch.float32) * 0.2
    speed = torch.rand(4, 6, 1) * 20 + 5
    x = speed * t
    y = torch.sin(t / 2)[None, None].expand(4, 6, -1) * 0.5 + torch.arange(6)[None, :, None] * 3.66
    traj = torch.stack([x, y], -1)
    hist, fut = traj[:, :, :16], traj[:, :, 16:]
    hm = torch.ones(4, 6, 16, dtype=torch.bool)
    vm = torch.ones(4, 6, dtype=torch.bool)
    fm = torch.ones(4, 6, 25, dtype=torch.bool)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = float(masked_nll(m(hist, hm, vm), fut, fm))
    for _ in range(30):
        loss = masked_nll(m(hist, hm, vm), fut, fm)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < first - 0.5


def test_ensemble_is_the_moment_matched_mixture_of_its_members():
    from gstcn.models.ensemble import Ensemble, mixture_to_gaussian

    torch.manual_seed(0)
    a, b = GSTCN(GSTCNConfig()).eval(), GSTCN(GSTCNConfig()).eval()
    hist = torch.cumsum(torch.rand(2, 4, 16, 2), dim=2)
    hm, vm = torch.ones(2, 4, 16, dtype=torch.bool), torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad():
        one = Ensemble([a, a])(hist, hm, vm)
        assert torch.allclose(one, a(hist, hm, vm), atol=1e-5)  # a mixture of one Gaussian is that Gaussian
        pa, pb, pe = a(hist, hm, vm).double(), b(hist, hm, vm).double(), Ensemble([a, b])(hist, hm, vm).double()
    assert torch.allclose(pe[..., :2], (pa[..., :2] + pb[..., :2]) / 2, atol=1e-5)
    # against the moments of draws from the 50/50 mixture, at one point
    i = (0, 1, 7)
    n = 200_000
    g = torch.Generator().manual_seed(0)
    pick = torch.rand(n, generator=g) < 0.5
    s = torch.where(pick[:, None], gaussian.sample(pa[i], n, g), gaussian.sample(pb[i], n, g))
    np.testing.assert_allclose(torch.cov(s.T), gaussian.covariance(pe[i]), rtol=0.03, atol=1e-4)
    assert mixture_to_gaussian(torch.stack([pa, pb])).shape == pa.shape


def test_two_point_cv_extrapolates_the_last_two_points():
    from gstcn.models.cv import LastTwoPointsCV

    t = torch.arange(16, dtype=torch.float64)
    hist = torch.zeros(1, 2, 16, 2, dtype=torch.float64)
    hist[0, 0, :, 0] = 4.0 * t  # 4 m per step, then a last step of 5 m: CV of the last two points uses 5
    hist[0, 0, -1, 0] = hist[0, 0, -2, 0] + 5.0
    hist[0, 1, :, 1] = 0.5 * t
    hm = torch.ones(1, 2, 16, dtype=torch.bool)
    hm[0, 1, -2] = False  # no point before t0: the Kalman filter's mean instead
    cv2 = LastTwoPointsCV(fut_steps=25, dt=0.2)
    out = cv2(hist, hm, torch.ones(1, 2, dtype=torch.bool))
    steps = torch.arange(1, 26, dtype=torch.float64)
    assert torch.allclose(out[0, 0, :, 0], hist[0, 0, -1, 0] + 5.0 * steps)
    kf = ConstantVelocityKF(fut_steps=25, dt=0.2)(hist, hm, torch.ones(1, 2, dtype=torch.bool))
    assert torch.allclose(out[0, 1], kf[0, 1]) and torch.allclose(out[..., 2:], kf[..., 2:])


def test_the_no_gcn_ablation_has_no_graph_layers_and_opens_older_checkpoints():
    """--no-gcn leaves the graph convolution out of the model and so out of its size; a checkpoint written
    when its unused layers were still built (their weights in the state dict) opens and predicts the same."""
    full, ablated = GSTCN(GSTCNConfig()), GSTCN(GSTCNConfig(use_gcn=False))
    c = GSTCNConfig().channels
    assert count_parameters(full) - count_parameters(ablated) == c * c + c + 1  # 1x1 conv and its PReLU
    assert not any(n.startswith("gcn") for n, _ in ablated.named_parameters())
    torch.manual_seed(0)
    old = GSTCN(GSTCNConfig(use_gcn=True))
    old.cfg.use_gcn = False  # the old ablation: its graph layers built, never used
    state = old.state_dict()
    assert any(k.startswith("gcn.") for k in state)
    ablated.load_state_dict(state)  # strict: only the unused graph weights are dropped
    hist = torch.randn(2, 5, 16, 2).cumsum(2)
    hm, vm = torch.ones(2, 5, 16, dtype=torch.bool), torch.ones(2, 5, dtype=torch.bool)
    torch.testing.assert_close(ablated.eval()(hist, hm, vm), old.eval()(hist, hm, vm))


@pytest.mark.parametrize("tde_layers, use_tde", [(5, True), (2, True), (5, False)])
def test_centre_stage_gives_scene_stages_rows_of_each_centre(tde_layers, use_tde):
    """Each centre's features through the TDE on the 2L + 1 vehicle indices around it alone (the online
    scene mode's path) equal the whole scene stage's rows: for centres at either end and inside scenes
    wider than that window, padded scenes among them, and scenes narrower than it."""
    from gstcn.models.gstcn import GSTCN, GSTCNConfig

    torch.manual_seed(3)
    m = GSTCN(GSTCNConfig(tde_layers=tde_layers, use_tde=use_tde)).eval()
    for n in (20, 7):
        B = 6
        hist = torch.cumsum(torch.randn(B, n, 16, 2), dim=2)
        mask = torch.rand(B, n, 16) > 0.1
        mask[..., -1] = True
        veh = torch.ones(B, n, dtype=torch.bool)
        veh[1, n - 4:] = False  # a padded scene
        centre = torch.tensor([0, n - 5, n // 2, n - 1, 3, 1])
        with torch.no_grad():
            full = m.scene_stage(hist, mask, veh).view(B, n, m.cfg.fut_steps, -1)[torch.arange(B), centre]
            got = m.centre_stage(hist, mask, veh, centre)
        torch.testing.assert_close(got, full, rtol=1e-5, atol=1e-5)


def test_bf16_centre_stage_is_near_the_bf16_scene_stages_rows():
    """The eager-bf16 path's online scene mode windows the TDE too (``Bf16Predictor.centre_stage``, under the
    same autocast): near its whole scene stage's rows, to bf16's rounding."""
    from gstcn.deploy.export import optimize
    from gstcn.models.gstcn import GSTCN

    torch.manual_seed(4)
    m = GSTCN().eval()
    bf = optimize(m, "eager-bf16")
    B, n = 4, 20
    hist = torch.cumsum(torch.randn(B, n, 16, 2), dim=2)
    mask = torch.ones(B, n, 16, dtype=torch.bool)
    veh = torch.ones(B, n, dtype=torch.bool)
    centre = torch.tensor([0, 7, 13, n - 1])
    with torch.no_grad():
        full = bf.scene_stage(hist, mask, veh).float().view(B, n, m.cfg.fut_steps, -1)[torch.arange(B), centre]
        got = bf.centre_stage(hist, mask, veh, centre).float()
        fp32 = m.centre_stage(hist, mask, veh, centre)
    assert (got - full).abs().max() <= 0.05 * full.abs().max()
    assert 0 < (got - fp32).abs().max() <= 0.05 * fp32.abs().max()  # rounded as bf16 (not fp32), near it
