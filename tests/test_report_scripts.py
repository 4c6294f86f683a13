"""The scripts that turn `gstcn evaluate` reports into the README's numbers, on hand-made reports."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _script(name):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _report(path, rmse, cv, nll, cov68):
    def part(r, **kw):
        return {"rmse": r, "rmse_avg": float(np.mean(r)), "rmse_centre": [x / 2 for x in r], "nll": nll,
                "coverage": {"0.68": cov68, "0.95": [0.95] * 5}, **kw}
    rep = {"split": "test", "scenes": 7, "results": {
        "GSTCN": {"mean": part(rmse), "best_of_5": part([x * 0.6 for x in rmse])},
        "CV (last 2 points)": {"mean": part(cv)}}}
    path.write_text(json.dumps(rep))
    return str(path)


def test_seed_summary_gives_mean_sd_ratios_and_coverage_ranges(tmp_path, capsys):
    """Two seeds: the per-horizon mean and sample sd, the average's multiple of CV, the coverage range."""
    cv = [1.0, 2.0, 3.0, 4.0, 5.0]
    a = _report(tmp_path / "a.json", [0.5, 1.0, 1.5, 2.0, 2.5], cv, 1.0, [0.60, 0.62, 0.64, 0.66, 0.68])
    b = _report(tmp_path / "b.json", [0.7, 1.2, 1.7, 2.2, 2.7], cv, 2.0, [0.70, 0.70, 0.70, 0.70, 0.70])
    assert _script("seed_summary").main([a, b]) == 0
    out = capsys.readouterr().out
    sd = np.std([0.5, 0.7], ddof=1)  # 0.141
    assert f"0.600 ± {sd:.3f} | 1.100 ± {sd:.3f}" in out and f"1.600 ± {sd:.3f}   (1..5 s | avg)" in out
    assert "best_of_5, all                   0.360 ±" in out
    assert "NLL                              1.500 ± 0.707" in out
    assert "each seed, mean avg              1.500 / 1.700" in out
    assert "x CV (last 2 points)             0.533 (its avg 3.000 m; per seed 0.500-0.567)" in out
    assert "below it at every horizon for every seed: True" in out
    assert "0.68 ellipses: 60.0-70.0% over seeds and horizons; mean per horizon 65.0 / 66.0 / 67.0 / 68.0 / 69.0" in out


def test_seed_summary_names_the_report_that_does_not_fit(tmp_path):
    """An unreadable report, one without the model, or one of other scenes: an error naming that file."""
    import pytest

    cv = [1.0, 2.0, 3.0, 4.0, 5.0]
    script = _script("seed_summary")
    a = _report(tmp_path / "a.json", [0.5, 1.0, 1.5, 2.0, 2.5], cv, 1.0, [0.68] * 5)
    other_cv = _report(tmp_path / "b.json", [0.5, 1.0, 1.5, 2.0, 2.5], [1.1, 2.0, 3.0, 4.0, 5.0], 1.0, [0.68] * 5)
    with pytest.raises(SystemExit, match=r"b\.json: scores other scenes than .*a\.json \(CV \(last 2 points\)"):
        script.main([a, other_cv])
    with pytest.raises(SystemExit, match=r"a\.json: no model 'V-LSTM' \(it has GSTCN, CV"):
        script.main([a, "--model", "V-LSTM"])
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(SystemExit, match=r"c\.json: not a `gstcn evaluate` report\.json"):
        script.main([a, str(tmp_path / "c.json")])


def test_centre_alone_coverage_keeps_the_near_neighbours_closed_up(tiny_data):
    """``scripts/centre_alone_coverage.py``'s scenes: ``--within R`` keeps the centre and the vehicles within
    R m of it along the road at t0, closed up in canonical order with the centre index following; alone
    keeps only the centre; the CV (which reads no neighbours) predicts the centre the same either way;
    ``shuffled`` reorders the vehicles and no more."""
    from gstcn.evaluation.evaluate import evaluate_predictor
    from gstcn.models.registry import build_model

    script = _script("centre_alone_coverage")
    _, _, ds = tiny_data
    idx = ds.indices("test")[:6]
    g = ds.gather(idx)
    lon = g["hist"][..., -1, 0]  # every member is observed at t0 in this traffic
    c = lon[np.arange(len(idx)), g["centre"]]
    near = script.within(20.0)(g)
    for b in range(len(idx)):
        n = int(g["veh_mask"][b].sum())
        want = [t for t, x in zip(g["track"][b, :n], lon[b, :n]) if abs(x - c[b]) <= 20.0]
        got = near["track"][b][near["veh_mask"][b]].tolist()
        assert got == want and 0 < len(got) < n  # the same order, some dropped
        assert near["track"][b, near["centre"][b]] == g["track"][b, g["centre"][b]]
        assert not near["veh_mask"][b, len(got):].any() and np.isnan(near["hist"][b, len(got):]).all()
    alone = script.centre_alone(g)
    assert (alone["veh_mask"].sum(1) == 1).all() and (alone["centre"] == 0).all()
    cv = build_model("cv", spec=ds.spec)
    with_all = evaluate_predictor(cv, ds, idx, k=0, groups=script.centre_group)["groups"]["centre"]
    by_itself = evaluate_predictor(cv, ds, idx, k=0, transform=script.centre_alone,
                                   groups=script.centre_group)["groups"]["centre"]
    np.testing.assert_allclose(with_all["rmse_centre"], by_itself["rmse_centre"], rtol=1e-9)
    # a random order keeps every vehicle and the centre; CS-LSTM, which places its neighbours by position,
    # predicts the centre the same
    mixed = script.shuffled(3)(g)
    for b in range(len(idx)):
        n = int(g["veh_mask"][b].sum())
        assert sorted(mixed["track"][b, :n].tolist()) == sorted(g["track"][b, :n].tolist())
        assert mixed["track"][b, mixed["centre"][b]] == g["track"][b, g["centre"][b]]
    assert any((mixed["track"][b] != g["track"][b]).any() for b in range(len(idx)))
    cs = build_model("cslstm", spec=ds.spec)
    as_is = evaluate_predictor(cs, ds, idx, k=0, groups=script.centre_group)["groups"]["centre"]
    reordered = evaluate_predictor(cs, ds, idx, k=0, transform=script.shuffled(3),
                                   groups=script.centre_group)["groups"]["centre"]
    np.testing.assert_allclose(as_is["rmse_centre"], reordered["rmse_centre"], rtol=1e-5)


def test_mirror_average_scores_a_student_t_model_as_its_t(tiny_data):
    """``scripts/mirror_average.py``'s mirrored predictor carries its model's degrees of freedom, so a t
    checkpoint is scored as its t in every column (before, the mirrored and averaged columns were scored as
    Gaussians of the same covariance); a per-vehicle model is refused by name."""
    import pytest
    import torch

    from gstcn import gaussian
    from gstcn.errors import ConfigError
    from gstcn.evaluation.evaluate import evaluate_predictor
    from gstcn.models.registry import build_model

    script = _script("mirror_average")  # defines, does not run: its main is behind __name__
    _, _, ds = tiny_data
    torch.manual_seed(0)
    m = build_model("gstcn", {"distribution": "student-t"}, spec=ds.spec).eval()
    with torch.no_grad():
        m.student_dof.raw.add_(torch.linspace(-1.5, 0.5, ds.spec.fut_steps))
    preds = script.predictors([m])
    for name, p in preds.items():
        torch.testing.assert_close(gaussian.fixed_dof(p), gaussian.fixed_dof(m), msg=name)
    idx = ds.indices("test")[:8]
    own = evaluate_predictor(m, ds, idx, k=0)["mean"]
    as_is = evaluate_predictor(preds["as is"], ds, idx, k=0)["mean"]
    assert as_is["nll"] == pytest.approx(own["nll"], rel=1e-6) and as_is["dof"] == pytest.approx(own["dof"])
    mirrored = evaluate_predictor(preds["mirrored"], ds, idx, k=0)["mean"]
    assert mirrored["dof"] == pytest.approx(own["dof"]) and np.isfinite(mirrored["nll"])
    with pytest.raises(ConfigError, match="student-t-vehicle"):
        script.Mirrored(build_model("gstcn", {"distribution": "student-t-vehicle"}, spec=ds.spec)).dof()
