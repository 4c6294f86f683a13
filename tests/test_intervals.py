"""The bootstrap intervals of `gstcn evaluate --bootstrap`: the block sums give exactly what resampling the
raw errors of whole blocks gives, and the command reports them for every model with the same blocks."""
import json

import numpy as np
import pytest
import torch

from gstcn import gaussian
from gstcn.evaluation.intervals import BlockSums, Bootstrap
from gstcn.spec import SceneSpec


def _scenes(S=30, N=4, seed=0):
    """S scenes of N vehicles: unit Gaussians (identity covariance) around random means, the truth drawn
    from them 1.5 to 2.5 times as wide, wider for later scenes, and a fifth of the points missing."""
    spec = SceneSpec()
    F = spec.fut_steps
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(S, N, F, 2, generator=g, dtype=torch.float64) * 3
    spread = torch.linspace(1.5, 2.5, S, dtype=torch.float64).view(S, 1, 1, 1)
    fut = mu + spread * torch.randn(S, N, F, 2, generator=g, dtype=torch.float64)
    mask = torch.rand(S, N, F, generator=g) > 0.2
    params = torch.cat([mu, torch.ones(S, N, F, 2, dtype=torch.float64), torch.zeros(S, N, F, 1, dtype=torch.float64)],
                       -1)
    centre = torch.randint(0, N, (S,), generator=g)
    return spec, mu, fut, mask, params, centre


def test_block_sums_give_what_resampling_the_raw_errors_of_whole_blocks_gives():
    spec, mu, fut, mask, params, centre = _scenes()
    S = mu.shape[0]
    block_of_scene = np.repeat(np.array([7, 3, 11, 5, 2, 9]), S // 6)  # six blocks of five scenes, keys unordered
    sums = BlockSums(spec, block_of_scene)
    for lo in range(0, S, 8):  # in batches, as evaluate feeds it
        sl = slice(lo, lo + 8)
        sums.update(np.arange(S)[sl], mu[sl], fut[sl], mask[sl], centre[sl], params[sl])
    boot = Bootstrap(resamples=300, seed=4)
    got = sums.intervals(boot)
    assert got["blocks"] == 6

    # by hand: the same draws of blocks (np.unique order), every drawn block's scenes pooled with multiplicity
    blocks = np.unique(block_of_scene)
    draws = np.random.default_rng(4).integers(0, len(blocks), (300, len(blocks)))
    idx = [s - 1 for s in spec.horizon_steps]
    m = mask.double()
    err2 = ((mu - fut) ** 2).sum(-1) * m
    d2 = gaussian.mahalanobis2(params, fut)
    r68 = gaussian.ellipse_radius2(0.68)
    nll = gaussian.nll(params, fut) * m
    rmse, rmse_c, cov68, nlls = [], [], [], []
    b = torch.arange(S)
    for row in draws:
        sc = np.concatenate([np.flatnonzero(block_of_scene == blocks[k]) for k in row])
        rmse.append(np.sqrt(err2[sc].sum((0, 1))[idx].numpy() / m[sc].sum((0, 1))[idx].numpy()))
        rmse_c.append(np.sqrt(err2[b, centre][sc].sum(0)[idx].numpy() / m[b, centre][sc].sum(0)[idx].numpy()))
        cov68.append((((d2[sc] <= r68).double() * m[sc]).sum((0, 1)) / m[sc].sum((0, 1)))[idx].numpy())
        nlls.append(float(nll[sc].sum() / m[sc].sum()))
    rmse, rmse_c, cov68 = map(np.array, (rmse, rmse_c, cov68))

    def band(x):
        return np.moveaxis(np.percentile(x, [2.5, 97.5], axis=0), 0, -1)

    np.testing.assert_allclose(got["rmse"], band(rmse), atol=1e-5)
    np.testing.assert_allclose(got["rmse_avg"], band(rmse.mean(1)), atol=1e-5)
    np.testing.assert_allclose(got["rmse_centre"], band(rmse_c), atol=1e-5)
    np.testing.assert_allclose(got["coverage"]["0.68"], band(cov68), atol=1e-5)
    np.testing.assert_allclose(got["nll"], band(np.array(nlls)), atol=1e-5)
    # the truth was drawn wider than the unit Gaussians: the 68% ellipses hold too few (17-40%), and
    # the interval says so at every horizon
    assert all(lo < hi < 0.5 for lo, hi in got["coverage"]["0.68"])


def test_one_block_gives_no_spread_and_a_bad_setting_is_refused():
    spec, mu, fut, mask, params, centre = _scenes(S=6)
    sums = BlockSums(spec, np.zeros(6, int))
    sums.update(np.arange(6), mu, fut, mask, centre, params)
    got = sums.intervals(Bootstrap(resamples=50))
    m = mask.double()
    point = ((((mu - fut) ** 2).sum(-1) * m).sum((0, 1)) / m.sum((0, 1))).sqrt()[[s - 1 for s in spec.horizon_steps]]
    assert got["blocks"] == 1
    np.testing.assert_allclose(np.array(got["rmse"])[:, 0], point.numpy(), atol=1e-5)
    np.testing.assert_allclose(np.array(got["rmse"])[:, 1], point.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="--bootstrap must be 0"):
        Bootstrap(resamples=-1)
    with pytest.raises(ValueError, match="--bootstrap-block"):
        Bootstrap(resamples=10, block_seconds=0)


def test_evaluate_cli_reports_intervals_for_every_model_over_the_same_blocks(tiny_data, tiny_checkpoint, tmp_path,
                                                                             capsys):
    from gstcn.cli import main

    _, npz, ds = tiny_data
    out = tmp_path / "rep"
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", str(npz), "--samples", "0",
                 "--bootstrap", "200", "--bootstrap-block", "5", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert "intervals (means; best of K: RMSE): 200 resamples" in printed.out
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["bootstrap"] == {"resamples": 200, "block_s": 5.0, "seed": 0, "level": 0.95}
    want_blocks = len(np.unique(ds.time_blocks(5.0)[0][ds.indices("test")]))
    assert want_blocks >= 3
    for name, r in rep["results"].items():
        iv, m = r["mean"]["intervals"], r["mean"]
        assert iv["blocks"] == want_blocks, name
        for (lo, hi), point in zip(iv["rmse"], m["rmse"]):
            assert 0 < lo <= hi and lo < 2 * point and hi > point / 2, name
        lo, hi = iv["rmse_avg"]
        assert lo <= hi and lo < 2 * m["rmse_avg"] and hi > m["rmse_avg"] / 2, name
        for p in ("0.68", "0.95"):
            assert all(0 <= lo <= hi <= 1 for lo, hi in iv["coverage"][p]), name
    # every model's RMSE over each CV's, from the same draws: paired, so the CVs' ratios to each other are
    # each other's reciprocals (up to the percentiles' interpolation)
    res = rep["results"]
    assert set(res["GSTCN"]["mean"]["intervals"]["ratio_to"]) == {"CV (Kalman)", "CV (last 2 points)"}
    kf_over_2 = res["CV (Kalman)"]["mean"]["intervals"]["ratio_to"]["CV (last 2 points)"]["rmse_avg"]
    two_over_kf = res["CV (last 2 points)"]["mean"]["intervals"]["ratio_to"]["CV (Kalman)"]["rmse_avg"]
    np.testing.assert_allclose(kf_over_2, 1 / np.array(two_over_kf)[::-1], rtol=0.02)
    assert "_replicates" not in json.dumps(rep)
    # two checkpoints (the same weights under another run's name): the second against the first as well, paired
    import shutil

    copy = tmp_path / "other" / "checkpoints" / "last.ckpt"
    copy.parent.mkdir(parents=True)
    shutil.copy(tiny_checkpoint, copy)
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), str(copy), "--data", str(npz),
                 "--samples", "0", "--no-cv", "--bootstrap", "50", "--bootstrap-block", "5",
                 "--out", str(tmp_path / "two")]) == 0
    two = json.loads((tmp_path / "two.json").read_text())["results"]
    names = list(two)
    same = two[names[1]]["mean"]["intervals"]["ratio_to"][names[0]]
    np.testing.assert_allclose(same["rmse_avg"], [1.0, 1.0])  # the same model: every draw's ratio is 1
    assert "ratio_to" not in two[names[0]]["mean"]["intervals"]
    rows = (tmp_path / "rep-intervals.csv").read_text().splitlines()
    per_model = [5 + len(r["mean"]["intervals"].get("ratio_to", {})) for r in res.values()]
    assert rows[0].startswith("model,prediction,vehicles,blocks,quantity") and len(rows) == 1 + sum(per_model)
    assert any(",RMSE / CV (last 2 points)," in row for row in rows)
    if want_blocks < 10:
        assert "warning: only" in printed.err
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", str(npz), "--samples", "0",
                 "--bootstrap", "-3"]) != 0
    assert "--bootstrap must be 0" in capsys.readouterr().err


def test_one_block_of_a_student_t_gives_the_metrics_own_coverage_and_nll():
    """A Student-t per step (dof [F]): a single block's interval is the point value, and that is what the
    metrics themselves give (``TrajectoryMetrics``) for the same predictions."""
    from gstcn.evaluation.metrics import TrajectoryMetrics

    spec, mu, fut, mask, params, centre = _scenes(S=8)
    dof = torch.linspace(2.5, 6.0, spec.fut_steps, dtype=torch.float64)
    sums = BlockSums(spec, np.zeros(8, int))
    sums.update(np.arange(8), mu, fut, mask, centre, params, dof)
    got = sums.intervals(Bootstrap(resamples=20))
    tm = TrajectoryMetrics(spec)
    tm.update(mu, fut, mask, centre, params, dof)
    ref = tm.compute()
    for p in ("0.68", "0.95"):
        np.testing.assert_allclose(np.array(got["coverage"][p]), np.array([ref["coverage"][p]] * 2).T, atol=1e-5)
    np.testing.assert_allclose(got["nll"], [ref["nll"]] * 2, atol=1e-5)
    np.testing.assert_allclose(np.array(got["rmse_centre"]), np.array([ref["rmse_centre"]] * 2).T, atol=1e-5)
    assert got["resamples_without_points"] == 0


def test_results_of_other_blocks_are_not_paired():
    from gstcn.evaluation.intervals import REPLICATES, paired_ratios

    spec, mu, fut, mask, params, centre = _scenes(S=12)
    results = {}
    for name, keys in (("A", [0, 1, 2]), ("B", [0, 1, 2]), ("C", [0, 1, 5])):
        s = BlockSums(spec, np.repeat(keys, 4))
        s.update(np.arange(12), mu * (1.1 if name == "B" else 1.0), fut, mask, centre, params)
        results[name] = {"mean": {"intervals": s.intervals(Bootstrap(resamples=30))}}
    paired_ratios(results, ["B", "C"])
    a = results["A"]["mean"]["intervals"]
    assert set(a["ratio_to"]) == {"B"}  # C: the same number of blocks, but other ones
    assert all(REPLICATES not in r["mean"]["intervals"] for r in results.values())


def test_best_of_k_and_the_mixture_get_intervals_from_the_same_draws(tiny_data, tiny_checkpoint, tmp_path):
    """With --samples K the best of K gets RMSE intervals (and its ratio over each CV's means, paired with
    the same blocks), and an ensemble's mixture row its means' RMSE intervals (no ellipses: no coverage)."""
    import shutil

    from gstcn.cli import main

    _, npz, ds = tiny_data
    copy = tmp_path / "other" / "checkpoints" / "last.ckpt"
    copy.parent.mkdir(parents=True)
    shutil.copy(tiny_checkpoint, copy)
    out = tmp_path / "rep"
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), str(copy), "--ensemble", "--data", str(npz),
                 "--samples", "5", "--bootstrap", "100", "--bootstrap-block", "5", "--out", str(out)]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    res = rep["results"]
    want_blocks = len(np.unique(ds.time_blocks(5.0)[0][ds.indices("test")]))
    mixture = [n for n in res if n.endswith("(mixture)")]
    assert len(mixture) == 1
    for name, r in res.items():
        iv, m = r["best_of_5"]["intervals"], r["best_of_5"]
        assert iv["blocks"] == want_blocks and "coverage" not in iv, name
        for (lo, hi), point in zip(iv["rmse"], m["rmse"]):
            assert 0 < lo <= hi and lo < 2 * point and hi > point / 2, name
        # the best of 5 over a CV's means: the same draws of blocks as the CV's own means' intervals
        ratio = iv["ratio_to"]["CV (last 2 points)"]["rmse_avg"] if name != "CV (last 2 points)" else None
        if ratio is not None:
            point = m["rmse_avg"] / res["CV (last 2 points)"]["mean"]["rmse_avg"]
            assert ratio[0] <= ratio[1] and ratio[0] < 1.5 * point and ratio[1] > point / 1.5, name
    mix = res[mixture[0]]["mean"]["intervals"]
    assert "coverage" not in mix and "nll" not in mix and mix["blocks"] == want_blocks
    assert mix["rmse_avg"][0] <= res[mixture[0]]["mean"]["rmse_avg"] * 1.5
    rows = (tmp_path / "rep-intervals.csv").read_text().splitlines()
    assert any(",best_of_5 (trajectory samples)," in row and "RMSE / CV (last 2 points) means" in row
               for row in rows)
    assert "_replicates" not in json.dumps(rep)


def test_vehicle_groups_get_their_own_intervals(tiny_data, tiny_checkpoint, tmp_path):
    """With --by-maneuver (any --by-*) each observed group's means get intervals over the same blocks, their
    rows named by the group; a group's interval brackets its own point estimate's neighbourhood."""
    from gstcn.cli import main

    _, npz, ds = tiny_data
    out = tmp_path / "rep"
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", str(npz), "--samples", "0", "--no-cv",
                 "--by-maneuver", "--bootstrap", "100", "--bootstrap-block", "5", "--out", str(out)]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    r = rep["results"]["GSTCN"]
    keep = r["groups"]["keeps lane"]
    iv = keep["intervals"]
    assert iv["blocks"] == r["mean"]["intervals"]["blocks"] and "ratio_to" not in iv
    for (lo, hi), point in zip(iv["rmse"], keep["rmse"]):
        assert 0 < lo <= hi and lo < 2 * point and hi > point / 2
    assert all(0 <= lo <= hi <= 1 for lo, hi in iv["coverage"]["0.68"])
    rows = (tmp_path / "rep-intervals.csv").read_text().splitlines()
    assert any(",keeps lane," in row and "68% ellipse holds" in row for row in rows)
    assert any(",all," in row for row in rows)
