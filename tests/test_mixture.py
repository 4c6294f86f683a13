"""Predictions with several modes scored as their mixture (``evaluation/mixture.py``): the mixture's NLL,
its highest-density coverage, sampling from it, and the "(mixture)" rows of ``gstcn evaluate``."""
import math

import pytest
import torch

from gstcn import gaussian
from gstcn.evaluation.evaluate import evaluate_all
from gstcn.evaluation.metrics import Coverage, pick_best
from gstcn.evaluation.mixture import HDRCoverage, Mixture, MixtureNLL, modes_of
from gstcn.models.ensemble import Ensemble
from gstcn.models.registry import build_model

LEVELS = (0.5, 0.68, 0.95)


def _params(B=48, N=6, F=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.zeros(B, N, F, 5, dtype=torch.float64)
    p[..., :2] = torch.randn(B, N, F, 2, generator=g, dtype=torch.float64) * 3
    p[..., 2:4] = torch.rand(B, N, F, 2, generator=g, dtype=torch.float64) * 2 + 0.2
    p[..., 4] = torch.rand(B, N, F, generator=g, dtype=torch.float64) * 1.8 - 0.9
    return p


def _draw_from(mix: Mixture, seed: int) -> torch.Tensor:
    """One true position per point [B, N, F, 2] drawn from the mixture itself (its mode by the weights)."""
    g = torch.Generator().manual_seed(seed)
    M, B, N = mix.weights.shape
    pick = torch.multinomial(mix.weights.permute(1, 2, 0).reshape(-1, M), 1, generator=g).reshape(B, N)
    x = gaussian.sample(mix.params, 1, g, mix._dof())[0]  # [M, B, N, F, 2]: a point of every mode
    return x.gather(0, pick[None, :, :, None, None].expand(1, B, N, *x.shape[-2:]))[0]


@pytest.mark.parametrize("dof", [None, torch.tensor([2.6, 3.0, 4.0, 7.0, 20.0], dtype=torch.float64)])
def test_one_mode_is_the_ellipse_and_the_single_distributions_nll(dof):
    p = _params()
    mix = Mixture(p[None], torch.ones(1, *p.shape[:2], dtype=torch.float64), None if dof is None else dof[None])
    # truths from a distribution 1.3 times wider, so that coverage is well away from nominal and checks the
    # region itself, not calibration
    y = p[..., :2] + 1.3 * (gaussian.sample(p, 1, torch.Generator().manual_seed(1), dof)[0] - p[..., :2])
    mask = torch.ones(p.shape[:3], dtype=torch.bool)
    assert torch.allclose(mix.nll(y), gaussian.nll(p, y, dof), atol=1e-10)
    ell, hdr = Coverage(5, LEVELS), HDRCoverage(5, LEVELS, list(range(5)), draws=256)
    ell.update(p, y, mask, dof)
    hdr.update(mix, y, mask)
    e, h = ell.compute(), hdr.compute()
    assert (e < torch.tensor(LEVELS, dtype=torch.float64)[:, None] - 0.03).all()  # the wider truths do fall outside
    # 1,440 points per step; the Monte Carlo estimate of each point's mass errs by about 0.03 near the edge
    assert (e - h).abs().max() < 0.03, (e, h)


def test_hand_made_two_lanes():
    """Two equally likely lanes 10 m apart, sigma 1 m: a truth on either lane's centre is inside the 68%
    region and has density 0.5 N(0; 0, 1); one half-way between lies outside even the 95% region, which the
    moment-matched Gaussian (sigma about 5 m across) would count inside its 68% ellipse."""
    p = torch.zeros(2, 1, 3, 1, 5, dtype=torch.float64)  # [M, B, N, F, 5]
    p[0, ..., 1], p[1, ..., 1] = -5.0, 5.0
    p[..., 2:4] = 1.0
    mix = Mixture(p, torch.full((2, 1, 3), 0.5, dtype=torch.float64))
    y = torch.tensor([[[[0.0, -5.0]], [[0.0, 5.0]], [[0.0, 0.0]]]], dtype=torch.float64)  # [B, N, F, 2]
    nll = mix.nll(y)[0, :, 0]
    assert torch.allclose(nll[:2], torch.full((2,), -math.log(0.5 / (2 * math.pi)), dtype=torch.float64))
    assert nll[2] == pytest.approx(-math.log(math.exp(-12.5) / (2 * math.pi)), abs=1e-9)
    u = mix.outside_mass(y, [0], 2000, torch.Generator().manual_seed(0))[0, :, 0]
    # at a mode's centre no draw is denser (u is then its randomised rank below 1 / 2001); half-way, almost all
    assert (u[:2] < 1 / 2001).all() and u[2] > 0.999
    cov = HDRCoverage(1, (0.68, 0.95), [0], draws=500)
    cov.update(mix, y, torch.ones(1, 3, 1, dtype=torch.bool))
    assert cov.compute()[:, 0].tolist() == pytest.approx([2 / 3, 2 / 3])
    from gstcn.models.ensemble import mixture_to_gaussian

    moment = mixture_to_gaussian(p[:, 0])  # [3, 1, 5]: sigma across sqrt(26)
    assert gaussian.mahalanobis2(moment, y[0])[2, 0] <= gaussian.ellipse_radius2(0.68)


def test_randomised_rank_is_calibrated_for_few_draws():
    """A calibrated single Gaussian scored with only 16 draws per point: the randomised rank keeps the
    coverage at nominal, where a plain count c / 16 could only reach 16 / 17 = 94.1% at the 95% and 99%
    levels."""
    p = _params(B=500, N=8, F=5, seed=9)
    y = gaussian.sample(p, 1, torch.Generator().manual_seed(10))[0]
    mix = Mixture(p[None], torch.ones(1, 500, 8, dtype=torch.float64))
    cov = HDRCoverage(5, (0.68, 0.95, 0.99), list(range(5)), draws=16)
    cov.update(mix, y, torch.ones(500, 8, 5, dtype=torch.bool))
    c = cov.compute().mean(-1)  # 20,000 points per level
    assert c.tolist() == pytest.approx([0.68, 0.95, 0.99], abs=0.006), c


@pytest.mark.parametrize("dof", [None, 3.5])
def test_calibrated_on_truths_drawn_from_the_mixture(dof):
    """Three maneuvers of unequal weight: truths drawn from the mixture fall in its 68% / 95% regions at those
    rates, while the most probable maneuver's own ellipse holds far fewer, and the mixture's NLL is lower."""
    p1 = _params(B=200, seed=2)
    modes = torch.stack([p1, p1.clone(), p1.clone()])
    modes[1, ..., 1] += 3.6
    modes[2, ..., 1] -= 3.6  # a lane to each side
    g = torch.Generator().manual_seed(3)
    w = torch.softmax(torch.randn(3, *p1.shape[:2], generator=g, dtype=torch.float64) * 1.5, 0)
    d = None if dof is None else torch.full((3, 5), dof, dtype=torch.float64)
    mix = Mixture(modes, w, d)
    y = _draw_from(mix, 4)
    mask = torch.ones(p1.shape[:3], dtype=torch.bool)
    hdr = HDRCoverage(5, LEVELS, list(range(5)), draws=64)
    hdr.update(mix, y, mask)
    h = hdr.compute()
    # 1,200 truths per step: a binomial standard deviation of 0.014 at the 50% level
    assert (h - torch.tensor(LEVELS, dtype=torch.float64)[:, None]).abs().max() < 0.045, h
    top = modes.gather(0, w.argmax(0)[None, :, :, None, None].expand(1, *modes.shape[1:]))[0]
    ell = Coverage(5, (0.68,))
    ell.update(top, y, mask, None if d is None else d[0])
    assert (ell.compute() < 0.6).all()
    nll = MixtureNLL()
    nll.update(mix, y, mask)
    assert float(nll.compute()) < float(gaussian.nll(top, y, None if d is None else d[0]).mean())


def test_trajectories_follow_the_weights_and_best_of_k_beats_the_mean():
    p1 = _params(B=200, N=4, seed=5)
    p1[..., 2:4] = 0.3
    modes = torch.stack([p1, p1.clone()])
    modes[1, ..., 1] += 4.0
    w = torch.stack([torch.full(p1.shape[:2], 0.2), torch.full(p1.shape[:2], 0.8)]).double()
    mix = Mixture(modes, w)
    s = mix.sample_trajectories(50, torch.Generator().manual_seed(6))  # [50, B, N, F, 2]
    near_second = ((s[..., 1] - modes[1, ..., 1]).abs() < 2.0).all(-1)  # every step of the trajectory
    assert near_second.double().mean().item() == pytest.approx(0.8, abs=0.01)
    y = _draw_from(mix, 7)
    mask = torch.ones(p1.shape[:3], dtype=torch.bool)
    best = pick_best(mix.sample_trajectories(5, torch.Generator().manual_seed(8)), y, mask)
    ade = lambda a: ((a - y) ** 2).sum(-1).sqrt().mean().item()
    assert ade(best) < 0.5 * ade(mix.mean())


def test_modes_of_cslstm_m_and_ensembles_only():
    torch.manual_seed(0)
    hist = torch.cumsum(torch.randn(2, 5, 16, 2) * 0.3 + torch.tensor([4.0, 0.0]), 2)
    hist[..., 1] += torch.arange(5.0)[None, :, None] * 3.66
    hm = torch.ones(2, 5, 16, dtype=torch.bool)
    vm = torch.ones(2, 5, dtype=torch.bool)
    assert modes_of(build_model("gstcn")) is None and modes_of(build_model("cslstm")) is None
    m = build_model("cslstm-m", {"distribution": "student-t"}).eval()
    with torch.no_grad():
        mix = modes_of(m)(hist, hm, vm)
        assert mix.params.shape == (6, 2, 5, 25, 5) and mix.dof.shape == (6, 25)
        assert torch.allclose(mix.weights.sum(0), torch.ones(2, 5, dtype=torch.float64))
        ens = Ensemble([build_model("gstcn").eval(), build_model("gstcn").eval()])
        emix = modes_of(ens)(hist, hm, vm)
        assert emix.weights.shape == (2, 2, 5) and (emix.weights == 0.5).all() and emix.dof is None
        assert torch.allclose(emix.mean().float(), ens(hist, hm, vm)[..., :2], atol=1e-5)
    mixed = Ensemble([build_model("gstcn"), build_model("gstcn", {"distribution": "student-t"})])
    assert modes_of(mixed) is None  # a Gaussian and a t member: no one family for the mixture


def test_evaluate_reports_the_mixture_beside_the_most_probable_maneuver(tiny_data):
    _, _, ds = tiny_data
    torch.manual_seed(0)
    m = build_model("cslstm-m", spec=ds.spec)
    rep = evaluate_all({"cs": m, "cv": build_model("cv", spec=ds.spec)}, ds, "test", k=3, by_maneuver=True)
    assert set(rep["results"]) == {"cs", "cs (mixture)", "cv"}  # the CV has one distribution per point
    one, mix = rep["results"]["cs"]["mean"], rep["results"]["cs (mixture)"]["mean"]
    assert mix["modes"] == 6 and "coverage_axes" not in mix and "coverage_axes" in one
    assert set(mix["coverage"]) == set(one["coverage"])  # every level of the reliability figure
    assert all(0 <= c <= 1 for c in mix["coverage"]["0.68"])
    assert mix["nll"] == mix["nll"] and rep["results"]["cs (mixture)"]["best_of_3"]["rmse_avg"] > 0
    assert set(rep["results"]["cs (mixture)"]["groups"]) == {"keeps lane", "changes lane"}
    # the mixture's density is at least the most probable maneuver's weight times that maneuver's density
    assert mix["nll"] <= one["nll"] + math.log(6)


def test_predict_samples_a_model_with_modes_from_its_mixture():
    """`gstcn predict --samples K` of CS-LSTM-M: trajectories from all six maneuvers by their probabilities
    (their average is the mixture's mean, not the most probable maneuver's), each a whole trajectory."""
    from gstcn.predict import sampled_trajectories

    torch.manual_seed(0)
    m = build_model("cslstm-m").eval()
    for q in m.parameters():
        q.data.mul_(3.0)  # maneuvers far apart and probabilities well away from one class
    hist = torch.cumsum(torch.randn(1, 4, 16, 2) * 0.3 + torch.tensor([4.0, 0.0]), 2)
    hm, vm = torch.ones(1, 4, 16, dtype=torch.bool), torch.ones(1, 4, dtype=torch.bool)
    with torch.no_grad():
        mix = modes_of(m)(hist, hm, vm)
        top = m(hist, hm, vm).double()
        s = sampled_trajectories(m, (hist, hm, vm), top, 4000, torch.Generator().manual_seed(1))
    assert s.shape == (4000, 1, 4, 25, 2)
    spread = (mix.params[..., :2] - mix.mean()).norm(dim=-1).max()
    err = (s.mean(0) - mix.mean()).norm(dim=-1).max()
    assert err < 0.05 * spread, (err, spread)
    assert (s.mean(0) - top[..., :2]).norm(dim=-1).max() > 5 * err  # not the most probable maneuver's draws


@pytest.mark.parametrize("dof", [None, torch.tensor([2.6, 3.0, 4.0, 7.0, 20.0], dtype=torch.float64)])
@pytest.mark.parametrize("trajectories", [False, True])
def test_drawing_only_the_picked_mode_gives_the_draws_of_every_mode_kept_at_it(dof, trajectories):
    """``mode=``: each draw from its own mode only (a sixth of the Student-t factors for CS-LSTM-M's six
    modes) gives exactly the draws of every mode with the picked one kept, from the same seed, so that
    reports stay reproducible across the change; also at a subset of the steps, as ``outside_mass`` draws."""
    M, k = 3, 7
    p = torch.stack([_params(B=4, N=3, seed=s) for s in range(M)])  # [M, B, N, F, 5]
    d = None if dof is None else torch.stack([dof + m for m in range(M)])[:, None, None, :]  # [M, 1, 1, F]
    pick = torch.randint(0, M, (k, 4, 3), generator=torch.Generator().manual_seed(3))
    draw = gaussian.sample_trajectories if trajectories else gaussian.sample
    every = draw(p, k, torch.Generator().manual_seed(5), d)  # [k, M, B, N, F, 2]
    kept = every.gather(1, pick[:, None, :, :, None, None].expand(k, 1, 4, 3, 5, 2))[:, 0]
    picked = draw(p, k, torch.Generator().manual_seed(5), d, mode=pick)
    assert picked.shape == (k, 4, 3, 5, 2)
    assert torch.equal(picked, kept)
    assert not torch.allclose(picked, every[:, 0])  # the modes differ: the pick matters
    steps = [1, 4]  # the horizons only, dof [M, 1, 1, H]
    ds = None if d is None else d[..., steps]
    every = draw(p[..., steps, :], k, torch.Generator().manual_seed(6), ds)
    kept = every.gather(1, pick[:, None, :, :, None, None].expand(k, 1, 4, 3, 2, 2))[:, 0]
    assert torch.equal(draw(p[..., steps, :], k, torch.Generator().manual_seed(6), ds, mode=pick), kept)
