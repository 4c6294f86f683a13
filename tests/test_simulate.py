"""SUMO freeway simulation: realistic, deterministic, NGSIM-format, preparable."""
from __future__ import annotations

import hashlib

import pytest

pytest.importorskip("sumo", reason="the simulator is the optional extra gstcn[sim] (eclipse-sumo)")

from gstcn.cli import main
from gstcn.data.ngsim import read_ngsim
from gstcn.data.prepare import prepare, summarize
from gstcn.data.simulate import SimConfig, simulate


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("sim") / "sim.txt"
    simulate(p, SimConfig(minutes=1.0, warmup_minutes=1.5, seed=7))
    return p


def test_simulation_is_deterministic(sim_file, tmp_path):
    again = tmp_path / "again.txt"
    assert main(["simulate", "--minutes", "1", "--warmup", "1.5", "--seed", "7", "--out", str(again)]) == 0
    h = lambda p: hashlib.sha256(p.read_bytes()).hexdigest()
    assert h(sim_file) == h(again)


def test_simulation_looks_like_a_freeway(sim_file):
    t = read_ngsim(sim_file)
    d = t.df
    assert t.report["layout"] == "txt"
    assert set(d["lane"].unique()) <= set(range(1, 7)) and d["lane"].nunique() == 6
    assert d["lon"].min() > -15 and d["lon"].max() < 650  # the 640 m study section
    for lane, g in d.groupby("lane"):  # 12 ft lanes, lane 1 leftmost
        assert abs(g["lat"].median() - (lane - 0.5) * 3.66) < 0.5
    # lane changes are smooth: lateral speed at 10 Hz stays below 2.5 m/s
    v = d.groupby("vehicle_id")["lat"].diff().abs().dropna() / 0.1
    assert v.max() < 2.5
    lc = (d.groupby("vehicle_id")["lane"].diff().fillna(0) != 0).sum()
    assert lc > 20


def test_prepare_simulated_file(sim_file, tmp_path):
    ds = prepare([sim_file], tmp_path / "sim.npz")
    s = summarize(ds)
    assert s["scenes"] > 200 and s["vehicles_per_scene"]["mean"] > 5
    assert s["preprocessing"]["points_removed_implausible"] == 0  # simulated data has no jumps


def test_bench_data_command_runs(sim_file, capsys):
    import json as _json

    assert main(["bench", "data", str(sim_file), "--copies", "2"]) == 0
    r = _json.loads(capsys.readouterr().out)
    assert r["recordings"] == 2 and r["rows"] == 2 * len(read_ngsim(sim_file).df) and r["prepare_rows_per_s"] > 0
