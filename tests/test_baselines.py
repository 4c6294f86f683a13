"""V-LSTM, CS-LSTM, CS-LSTM-M: shapes, the social grid, maneuver labels, a CV case by hand, learning."""
from __future__ import annotations

import pytest
import torch

from gstcn.data.batching import SceneBatch
from gstcn.models.baselines import CELL_LON, CSLSTM, CSLSTMConfig, maneuver_labels
from gstcn.models.cv import ConstantVelocityKF
from gstcn.models.gstcn import count_parameters
from gstcn.models.registry import REGISTRY, build_model, names
from gstcn.training.loss import training_loss


def _batch(B=3, N=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    v = 10 + 20 * torch.rand(B, N, 1, 1, generator=g)
    t = torch.arange(-15, 26, dtype=torch.float32).view(1, 1, -1, 1) * 0.2
    lane = torch.randint(0, 3, (B, N, 1, 1), generator=g).float()
    start = torch.rand(B, N, 1, 1, generator=g) * 100 - 50
    x = start + v * t
    y = lane * 3.66 + 0.02 * torch.randn(B, N, 41, 1, generator=g)
    traj = torch.cat([x, y], -1)
    traj = traj - traj[:, :1, 15:16]
    vm = torch.ones(B, N, dtype=torch.bool)
    vm[0, 4:] = False
    hm = torch.ones(B, N, 16, dtype=torch.bool)
    fm = torch.ones(B, N, 25, dtype=torch.bool) & vm[..., None]
    return SceneBatch(hist=traj[:, :, :16], fut=traj[:, :, 16:], hist_mask=hm, fut_mask=fm, veh_mask=vm,
                      centre=torch.zeros(B, dtype=torch.long), origin=torch.zeros(B, 2, dtype=torch.float64),
                      track=torch.zeros(B, N, dtype=torch.long), scene=torch.arange(B))


@pytest.mark.parametrize("arch", list(REGISTRY))
def test_shapes_finite_and_padding_independent(arch):
    torch.manual_seed(0)
    m = build_model(arch).eval()
    b = _batch()
    out = m(*b.inputs)
    assert out.shape == (3, 6, 25, 5)
    assert torch.isfinite(out).all()
    assert (out[..., 2:4][b.veh_mask] > 0).all() and (out[..., 4].abs() < 1).all()
    # a scene alone gives the same predictions as inside a padded batch
    alone = m(b.hist[:1, :4], b.hist_mask[:1, :4], b.veh_mask[:1, :4])
    assert torch.allclose(alone[0], out[0, :4], atol=1e-5)


def test_registry_holds_every_predictor_and_is_the_one_list():
    """CV is a registered predictor like the others; the CLI's --model choices, the experiments' baselines
    and the bench's baselines are read from the registry."""
    from gstcn.bench.infer import BASELINES as BENCH_BASELINES
    from gstcn.cli import build_parser
    from gstcn.experiments.suite import BASELINES, UNTRAINED

    assert set(REGISTRY) == {"gstcn", "vlstm", "cslstm", "cslstm-m", "cv", "cv2"}
    assert names(trained=False) == ["cv", "cv2"] and list(UNTRAINED) == ["cv", "cv2"]
    assert list(BASELINES) == ["vlstm", "cslstm", "cslstm-m"]
    assert set(BENCH_BASELINES) == {*BASELINES, "cv", "cv2"}
    train = next(a for a in build_parser()._subparsers._group_actions[0].choices["train"]._actions
                 if a.dest == "model")
    assert train.choices == names(trained=True)


def test_model_flags_come_from_the_config_fields():
    from gstcn.cli import build_parser
    from gstcn.models.gstcn import GSTCNConfig
    from gstcn.models.registry import config_from_flags

    p = build_parser()
    base = ["train", "--data", "d.npz", "--run", "r"]
    a = p.parse_args(base + ["--no-gcn", "--tde-layers", "3", "--adjacency", "ones"])
    cfg = config_from_flags("gstcn", a)
    assert (cfg.use_gcn, cfg.tde_layers, cfg.adjacency) == (False, 3, "ones")
    assert config_from_flags("gstcn", p.parse_args(base)) == GSTCNConfig()  # defaults written once
    a = p.parse_args(base + ["--model", "vlstm", "--encoder", "16"])
    assert config_from_flags("vlstm", a).encoder == 16
    with pytest.raises(ValueError, match=r"--tde-layers \(gstcn\): not an option of model 'vlstm'"):
        config_from_flags("vlstm", p.parse_args(base + ["--model", "vlstm", "--tde-layers", "3"]))


def test_parameter_counts_are_reported_and_distinct():
    n = {a: count_parameters(build_model(a)) for a in names(trained=True)}
    assert n["gstcn"] == 40_220
    assert n["gstcn"] < n["vlstm"] < n["cslstm"] < n["cslstm-m"]


def test_social_grid_places_a_neighbour_in_the_right_cell():
    """CS-LSTM: a neighbour 2 cells ahead in the left lane must land in row 6 - 2, column 0 of the 13 x 3
    grid, and a vehicle outside the grid must not influence the target at all."""
    torch.manual_seed(0)
    m = CSLSTM(CSLSTMConfig()).eval()
    seen = {}
    m._social = lambda grid: seen.setdefault("g", grid.detach().clone()).flatten(1)[:, :80]
    hist = torch.zeros(1, 3, 16, 2)
    hist[0, :, :, 0] = torch.arange(16.0) - 15  # everyone moves 1 m per step
    hist[0, 1, :, 0] += 2 * CELL_LON
    hist[0, 1, :, 1] -= 3.66  # left (lat grows to the right)
    hist[0, 2, :, 0] += 200  # far ahead: outside the grid
    m.context(hist, torch.ones(1, 3, 16, dtype=torch.bool), torch.ones(1, 3, dtype=torch.bool))
    g = seen["g"]  # [targets, E, 13, 3]
    nz = [tuple(ix.tolist()) for ix in torch.nonzero(g[0].abs().sum(0))]
    assert nz == [(4, 0)]
    assert g[2].abs().sum() == 0  # the far vehicle has nobody in its grid


def test_maneuver_labels():
    b = _batch(B=1, N=4)
    fut, hist = b.fut.clone(), b.hist
    fut[0, 0, :, 1] = hist[0, 0, -1, 1] - torch.linspace(0, 3.66, 25)  # to the left lane
    fut[0, 1, :, 1] = hist[0, 1, -1, 1] + torch.linspace(0, 3.66, 25)  # to the right lane
    v = (hist[0, 2, -1, 0] - hist[0, 2, 0, 0]) / 3.0
    fut[0, 2, :, 0] = hist[0, 2, -1, 0] + 0.5 * v * torch.arange(1, 26) * 0.2  # halves its speed
    fut[0, 2, :, 1] = hist[0, 2, -1, 1]
    lat, lon = maneuver_labels(hist, fut, b.fut_mask)
    assert lat[0, :3].tolist() == [1, 2, 0]
    assert lon[0, 2] == 1 and lon[0, 0] == 0 and lon[0, 3] == 0
    # the braking vehicle entered sensor range 1 s before t0 (a truncated history, filled standing at its
    # first observed point): from the observed part its speed, and so its braking, is still seen; from the
    # whole filled history it would read as slow and the label as normal
    hm = b.hist_mask.clone()
    hm[0, 2, :-6] = False
    filled = hist.clone()
    filled[0, 2, :-6] = hist[0, 2, -6]
    assert maneuver_labels(filled, fut, b.fut_mask, hist_mask=hm)[1][0, 2] == 1
    assert maneuver_labels(filled, fut, b.fut_mask)[1][0, 2] == 0
    hm[0, 2, :-1] = False  # seen at t0 only: no speed, normal
    assert maneuver_labels(filled, fut, b.fut_mask, hist_mask=hm)[1][0, 2] == 0
    full = maneuver_labels(hist, fut, b.fut_mask, hist_mask=b.hist_mask)
    assert [x.tolist() for x in full] == [x.tolist() for x in (lat, lon)]


def test_cslstm_m_modes_and_most_probable_mode():
    torch.manual_seed(0)
    m = build_model("cslstm-m").eval()
    b = _batch()
    params, probs = m.forward_modes(*b.inputs)
    assert params.shape == (6, 3, 6, 25, 5)
    assert torch.allclose(probs.sum(0), torch.ones(3, 6), atol=1e-5)
    best = probs.argmax(0)  # [B, N]
    pick = params.gather(0, best[None, ..., None, None].expand(1, 3, 6, 25, 5))[0]
    out = m(*b.inputs)
    vm = b.veh_mask
    assert torch.allclose(pick[vm], out[vm], atol=1e-6)


def test_cv_kalman_solved_by_hand():
    """A vehicle at exactly constant velocity, measured without noise: the filter's means are the straight
    line x_k = x_0 + v k dt (to the filter's convergence), and sigma grows with the horizon."""
    hist = torch.zeros(1, 1, 16, 2, dtype=torch.float64)
    hist[0, 0, :, 0] = torch.arange(16) * 0.2 * 25.0  # 25 m/s
    hist[0, 0, :, 1] = 1.5
    kf = ConstantVelocityKF(fut_steps=25, dt=0.2)
    out = kf(hist, torch.ones(1, 1, 16, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool))
    expect_x = hist[0, 0, -1, 0] + 25.0 * 0.2 * torch.arange(1, 26, dtype=torch.float64)
    assert torch.allclose(out[0, 0, :, 0], expect_x, atol=0.05)
    assert torch.allclose(out[0, 0, :, 1], torch.full((25,), 1.5, dtype=torch.float64), atol=1e-6)
    assert (out[0, 0, 1:, 2] > out[0, 0, :-1, 2]).all()


@pytest.mark.parametrize("arch", ["vlstm", "cslstm", "cslstm-m"])
def test_a_few_training_steps_reduce_the_loss(arch):
    torch.manual_seed(0)
    m = build_model(arch).train()
    b = _batch(B=8, N=6, seed=1)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)

    def loss():
        return training_loss(m, b)

    with torch.no_grad():
        first = float(loss())
    for _ in range(30):
        opt.zero_grad()
        lo = loss()
        lo.backward()
        opt.step()
    with torch.no_grad():
        assert float(loss()) < first - 0.3


def test_train_and_evaluate_a_baseline_from_the_command_line(smallest_data, tmp_path, capsys):
    from gstcn.cli import main
    from gstcn.models.checkpoint import load_model

    _, npz, _ = smallest_data
    assert main(["train", "--model", "cslstm-m", "--data", str(npz), "--run", str(tmp_path / "r"), "--epochs", "1",
                 "--patience", "0"]) == 0
    best = tmp_path / "r" / "checkpoints" / "best.ckpt"
    m = load_model(best)
    assert type(m).__name__ == "CSLSTM" and m.cfg.use_maneuvers
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(best), "--data", str(npz), "--samples", "0"]) == 0
    out = capsys.readouterr().out
    assert "| CS-LSTM-M | mean | all |" in out and "| CV (Kalman) | mean | all |" in out


RECIPE_OPTIONS = {"observed_input": True, "base_velocity": "own-or-neighbours"}


@pytest.mark.parametrize("options", [{}, RECIPE_OPTIONS], ids=["defaults", "recipe-options"])
@pytest.mark.parametrize("arch", ["cslstm", "cslstm-m"])
def test_cslstm_as_published_equals_the_one_pass_version(arch, options):
    """The published form (all targets in one batch, every target's neighbours stacked and encoded anew
    for it, scattered into its grid, targets decoded) and the one-pass version that encodes each vehicle
    once give the same predictions, on scenes with padding; also with the recipe's observed flags and
    base velocity, on vehicles that entered during the history."""
    from gstcn.bench.infer import Published
    from gstcn.deploy.export import example_inputs

    torch.manual_seed(0)
    m = build_model(arch, options).eval()
    hist, hm, vm = example_inputs(40, 2, seed=3)
    vm[1, 30:] = False  # the second scene holds 30 vehicles
    hm[0, 5, :-1] = False  # seen at t0 only: its base velocity comes from its neighbours
    hm[1, 7, :-2] = False
    with torch.no_grad():
        one_pass = m(hist, hm, vm)
        pub = Published(m)
        inputs = pub.prepare(hist, hm, vm)
        published = pub(*inputs)
    assert published.shape == (70, 25, 5)
    assert inputs[1].shape[1] > 70  # neighbours are stacked per target: more rows than vehicles
    assert torch.allclose(one_pass[vm], published, atol=1e-5)


@pytest.mark.parametrize("arch", ["vlstm", "cslstm", "cslstm-m"])
def test_baselines_take_the_recipe_model_options(arch):
    """The recipe's entering-vehicle options work for the baselines as for GSTCN: base_velocity
    own-or-neighbours gives exactly the predictions of 'own' (same weights) where every vehicle's recent
    history was observed and changes only a vehicle seen at t0 alone; observed_input adds the observed
    flags as an input, so a filled history no longer looks like a stopped vehicle."""
    torch.manual_seed(0)
    own = build_model(arch).eval()
    mixed = build_model(arch, {"base_velocity": "own-or-neighbours"}).eval()
    mixed.load_state_dict(own.state_dict())
    b = _batch()
    hist, hm, vm = b.inputs
    with torch.no_grad():
        assert torch.allclose(own(hist, hm, vm), mixed(hist, hm, vm), atol=1e-6)
        entering = hm.clone()
        entering[1, 2, :-1] = False
        filled = hist.clone()
        filled[1, 2, :-1] = hist[1, 2, -1]  # filled as the pipeline fills it (standing at its t0 position)
        a, c = own(filled, entering, vm), mixed(filled, entering, vm)
    # own: a vehicle filled as standing has no velocity; own-or-neighbours moves it with its neighbours
    moved_own = (a[1, 2, -1, :2] - filled[1, 2, -1]).norm()
    moved_mixed = (c[1, 2, -1, :2] - filled[1, 2, -1]).norm()
    assert moved_mixed > moved_own + 50  # neighbours drive 10-30 m/s: 50+ m in 5 s
    others = torch.ones(3, 6, dtype=torch.bool)
    others[1, 2] = False
    assert torch.allclose(a[others], c[others], atol=1e-6)

    flagged = build_model(arch, {"observed_input": True}).eval()
    assert flagged.embed.in_features == 3
    with torch.no_grad():
        differs = flagged(filled, entering, vm)[1, 2] - flagged(filled, hm, vm)[1, 2]
    assert differs.abs().max() > 1e-6
