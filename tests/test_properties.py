"""Hypothesis property tests: whatever numbers a file or a caller gives, the readers and the predictors
either return finite, in-range results or raise the package's DataError; never a crash or an inf."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gstcn.data.ngsim import TXT_COLUMNS, read_ngsim
from gstcn.deploy.online import OnlinePredictor
from gstcn.errors import DataError
from gstcn.models.gstcn import GSTCN, GSTCNConfig
from gstcn.predict import MAX_COORD, predict_arrays

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                      st.sampled_from([0.0, -1.0, 1e300, 4e4, 0.5, 1e9, -1e9, 12.0]))
PLAUSIBLE = st.floats(-500.0, 2000.0)


@st.composite
def ngsim_rows(draw):
    """A small NGSIM text table: mostly plausible rows, some fields replaced by any float at all."""
    n = draw(st.integers(1, 30))
    rows = []
    for i in range(n):
        row = [draw(st.integers(1, 4)), i // draw(st.integers(1, 3)), n, 1118846980000 + 100 * i,
               draw(PLAUSIBLE), draw(PLAUSIBLE), 0, 0, draw(st.floats(5, 60)), 6.0, 2, 30.0, 0.0,
               draw(st.integers(1, 6)), 0, 0, 0.0, 0.0]
        for j in draw(st.lists(st.integers(0, len(TXT_COLUMNS) - 1), max_size=2)):
            row[j] = draw(ANY_FLOAT)
        rows.append(row)
    return rows


@SETTINGS
@given(rows=ngsim_rows())
def test_ngsim_reader_gives_sane_tracks_or_a_named_error(tmp_path, rows):
    p = tmp_path / "h.txt"
    p.write_text("\n".join(" ".join(repr(v) if isinstance(v, float) else str(v) for v in r) for r in rows) + "\n")
    try:
        t = read_ngsim(p)
    except DataError as exc:
        assert "h.txt" in str(exc)
        return
    d = t.df
    assert np.isfinite(d[["lon", "lat", "length", "width"]].to_numpy(float)).all()
    assert (d["lane"] >= 0).all() and (d["lane"] <= 1000).all()
    assert (d["length"] > 0).all() and (d["vehicle_id"] >= 0).all()
    assert np.abs(d[["lon", "lat"]].to_numpy()).max() < 1e5
    assert not d.duplicated(["recording", "vehicle_id", "frame"]).any()


@pytest.fixture(scope="module")
def model():
    return GSTCN(GSTCNConfig()).eval()


@SETTINGS
@given(n=st.integers(0, 5), data=st.data())
def test_predict_arrays_gives_finite_gaussians_or_a_named_error(model, n, data):
    T = model.cfg.hist_steps
    base = np.cumsum(np.full((max(n, 1), T, 2), [2.0, 0.0]), axis=1)[:n] + np.arange(n)[:, None, None] * 8.0
    h = base.copy()
    for _ in range(data.draw(st.integers(0, 3))):
        if n:
            h[data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, T - 1)), data.draw(st.integers(0, 1))] = \
                data.draw(ANY_FLOAT)
    centre = data.draw(st.one_of(st.integers(-1, n), st.just(0)))
    # what is wrong with this input, in the words the error must use (nothing: no error allowed)
    wrong = []
    if n == 0:
        wrong.append("no vehicle")
    if np.isinf(h).any():
        wrong.append("infinite")
    if (np.abs(h[np.isfinite(h)]) > MAX_COORD).any():
        wrong.append("beyond")
    if not 0 <= centre < n:
        wrong.append("centre")
    if n and np.isnan(h[:, -1]).any():
        wrong.append("observed at the last history point")
    try:
        mu, cov = predict_arrays(model, h, centre=centre)
    except DataError as exc:
        assert wrong and any(w in str(exc) for w in wrong), (str(exc), wrong)
        return
    assert not wrong, wrong
    assert mu.shape == (n, model.cfg.fut_steps, 2) and cov.shape == (n, model.cfg.fut_steps, 2, 2)
    assert np.isfinite(mu).all() and np.isfinite(cov).all()
    assert (np.linalg.eigvalsh(cov) > 0).all()


@SETTINGS
@given(frames=st.lists(st.tuples(ANY_FLOAT, st.lists(ANY_FLOAT, min_size=2, max_size=2)), min_size=1, max_size=8))
def test_online_predictor_rejects_bad_frames_without_changing_state(model, frames):
    """Any sequence of (t, one vehicle's position) frames: a frame is either taken or refused with a
    DataError, and a refused frame leaves the predictor as it was (a good frame after it is taken)."""
    pred = OnlinePredictor(model)
    last = None
    for t, xy in frames:
        before = (pred._last_t, len(pred.tracks))
        try:
            out = pred.update(t, [1], [xy])
        except DataError:
            assert (pred._last_t, len(pred.tracks)) == before
            continue
        assert np.isfinite(out.mean).all()
        last = float(t)
    good_t = (last if last is not None else 0.0) + 0.2
    if abs(good_t) < 1e10:
        assert np.isfinite(pred.update(good_t, [1], [[0.0, 0.0]]).mean).all()
