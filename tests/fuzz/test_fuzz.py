"""A seeded subset of the reader fuzzer (tests/fuzz/harness.py; the long run: ``python tests/fuzz/harness.py
--cases 10000``): mutated NGSIM (text, CSV, per-vehicle rows) and CommonRoad files through ``prepare``, each
under a watchdog and an address-space limit. Every case must end in a dataset that passes the output
checks or in a DataError naming the file; nothing else."""
from __future__ import annotations

import harness

from conftest import SHARED_DATA


def test_seeded_fuzz_cases_crash_hang_or_corrupt_nothing():
    rep = harness.run(cases=420, base_seed=1, workers=2, timeout=60.0, memory_mb=4096)
    fails = rep["failures"]
    assert not fails, "\n".join(f"case {f['index']} ({f['seed']}, {f['mutations']}): {f['outcome']}: "
                                f"{f.get('message')}" for f in fails[:10])
    assert rep["cases"] == 420
    # the harness has teeth: every seed file yields both written datasets and named errors
    kinds = set(rep["seed_kinds"].values())
    assert {"ngsim-txt", "ngsim-csv"} <= kinds
    if SHARED_DATA.exists():  # CI: the real files are seeds too
        assert {"ngsim-partial", "commonroad"} <= kinds
    for seed, counts in rep["by_seed"].items():
        assert counts.get("ok", 0) > 0 and counts.get("error", 0) > 0, (seed, counts)
    assert rep["peak_rss_mb"] < 2048


def test_a_mutated_case_is_the_same_case_every_time():
    seeds = harness.build_seeds()
    a, b = harness.make_case(seeds, 17, 3), harness.make_case(seeds, 17, 3)
    assert a["data"] == b["data"] and a["mutations"] == b["mutations"]
    assert harness.make_case(seeds, 18, 3)["data"] != a["data"]


def test_the_watchdog_and_the_output_check_catch_what_they_are_for(tmp_path, monkeypatch):
    """A reader that hangs is reported as a hang, and a dataset with an inf position as garbage."""
    import time

    import numpy as np

    import gstcn.data.prepare as prep

    seeds = harness.build_seeds()
    case = harness.make_case(seeds, 0, 0)
    monkeypatch.setattr(prep, "load_tracks", lambda *a, **k: time.sleep(30))
    assert harness.run_case(case, str(tmp_path), timeout=0.5)["outcome"] == "hang"
    monkeypatch.undo()
    good = prep.prepare([_write(tmp_path, seeds[0])])
    good.pos[np.flatnonzero(good.valid)[:3]] = np.inf
    out = tmp_path / "bad.npz"
    monkeypatch.setattr(type(good), "check", lambda self, name: None)  # past the package's own check
    good.save(out)
    assert any("non-finite" in p for p in harness.check_dataset(out))


def _write(tmp_path, seed):
    p = tmp_path / f"seed{seed.suffix}"
    p.write_bytes(seed.data)
    return p


def test_a_worker_that_dies_fails_its_own_case_only(monkeypatch):
    """A case that kills its worker process (as a segfault would) is reported as died; the cases that
    were in flight with it are rerun and keep their own outcomes (workers are forked: they see the patch)."""
    import os

    real = harness.run_case

    def run_case(case, workdir, timeout):
        if case["index"] == 3:
            os._exit(1)
        return real(case, workdir, timeout)

    monkeypatch.setattr(harness, "run_case", run_case)
    rep = harness.run(cases=8, base_seed=0, workers=2, timeout=60.0)
    assert rep["cases"] == 8
    assert [f["index"] for f in rep["failures"]] == [3] and rep["failures"][0]["outcome"] == "died"
