"""Leak-free splits over recordings that overlap in time (the shared CommonRoad US-101 scenes)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from conftest import synthetic_tracks
from gstcn.data.overlap import Link, find_links, group_recordings
from gstcn.data.prepare import prepare, summarize
from gstcn.data.scenes import SPLITS, SplitConfig, assign_splits
from gstcn.data.tracks import SourceTransform, Tracks
from gstcn.errors import DataError

# pairs listed in ../shared/data/README.md (file numbers) that are both in the folder (file 7 is not)
OVERLAPPING = {(4, 18), (4, 27), (13, 24), (14, 24), (15, 28), (18, 27), (21, 22), (25, 28)}


def _num(rec: str) -> int:
    return int(rec.split("-")[1].split("_")[0])


@pytest.fixture(scope="module")
def us101(commonroad_dir):
    return prepare([commonroad_dir], split_cfg=SplitConfig(method="time", seed=0))


def test_the_listed_overlapping_files_are_found_and_no_others(us101):
    links = [Link(**d) for d in us101.meta["groups"]["links"]]
    assert {tuple(sorted((_num(ln.a), _num(ln.b)))) for ln in links} == OVERLAPPING
    by = {tuple(sorted((_num(ln.a), _num(ln.b)))): ln for ln in links}
    # the README counts 29 and 27 shared vehicles; steps a vehicle repeats (steady motion) are not used
    assert by[(18, 27)].vehicles >= 25 and by[(14, 24)].vehicles >= 25
    # offsets agree around the triangle 4-18-27: (18 - 27) + (27 - 4) = (18 - 4)
    assert by[(18, 27)].frame_offset + by[(4, 27)].frame_offset == by[(4, 18)].frame_offset
    s = summarize(us101)["recording_groups"]
    assert s == {"groups": 11, "recordings_sharing_moments": 11, "linked_pairs": 8}


def test_summary_says_how_little_independent_traffic_the_us101_splits_hold(us101):
    """The 18 crops are mostly one 8 s window each: the time split's 590 windows start at a few dozen
    moments of 11 recording groups, and `gstcn summary` says so per split (a split's windows that start at
    one moment of one crop are one snapshot of traffic, however many vehicles are its centres)."""
    t = summarize(us101)["traffic_per_split"]
    group, offset = us101.recording_groups()
    for name in SPLITS:
        idx = us101.indices(name)
        moments = set(zip(group[us101.sc_rec[idx]].tolist(), (us101.sc_t0 + offset[us101.sc_rec])[idx].tolist()))
        assert t[name] == {"groups": len(set(group[us101.sc_rec[idx]].tolist())), "moments": len(moments)}
        assert t[name]["moments"] < len(idx) / 10  # every moment is the centre of many windows
    assert sum(v["groups"] for v in t.values()) <= 11


def _moments(ds, split: int, future_only: bool) -> set:
    """(group, vehicle id, moment on the group's time axis) of every valid point of the split's scenes."""
    group, offset = ds.recording_groups()
    idx = ds.indices(SPLITS[split])
    g = ds.gather(idx)
    c = ds.config
    rel = np.arange(-(c.hist_steps - 1), c.fut_steps + 1) * c.step
    frames = ds.sc_t0[idx][:, None, None] + rel[None, None, :] + offset[ds.sc_rec[idx]][:, None, None]
    ok = np.concatenate([g["hist_mask"] & (not future_only), g["fut_mask"]], axis=2)
    b, n, t = np.nonzero(ok)
    tr = g["track"][b, n]
    return set(zip(group[ds.trk_rec[tr]].tolist(), ds.trk_vid[tr].tolist(), frames[b, 0, t].tolist()))


@pytest.mark.parametrize("method", ["time", "vehicle"])
def test_no_vehicle_moment_of_the_ground_truth_is_in_two_splits(us101, method):
    ds = assign_splits(us101.subset(np.arange(len(us101))), SplitConfig(method=method, seed=0))
    future_only = method == "vehicle"  # the vehicle split shares neighbours' histories as inputs, by design
    sets = [_moments(ds, k, future_only) for k in range(3)]
    assert all(len(s) > 0 for s in sets)
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])


def test_splitting_files_as_time_blocks_would_leak(us101):
    """The same check on the split made without the groups (one block per file, as before) fails: the test
    above has teeth."""
    ds = us101.subset(np.arange(len(us101)))
    real = ds.meta["groups"]
    ds.meta = {**ds.meta, "groups": {}}
    for seed in range(5):
        assign_splits(ds, SplitConfig(method="time", seed=seed))
        ds.meta["groups"] = real  # score the moments on the true time axes
        sets = [_moments(ds, k, False) for k in range(3)]
        ds.meta["groups"] = {}
        if (sets[0] & sets[2]) or (sets[0] & sets[1]) or (sets[1] & sets[2]):
            return
    pytest.fail("no seed of the per-file split shared a vehicle-moment between splits")


def _tracks(df, transforms=None):
    df = df.assign(frame=df["frame"].astype(np.int64))
    return Tracks(df.reset_index(drop=True), transforms or {}, source="test")


def test_two_files_that_disagree_on_a_shared_moment_are_an_error():
    a = synthetic_tracks(n_lanes=2, per_lane=3, seconds=10, recording="a")
    a["lon"] += 0.3 * np.sin(a["frame"] * 0.37 + a["vehicle_id"])  # not constant speed: steps differ
    b = a.assign(recording="b")
    b.loc[(b["vehicle_id"] == 2) & (b["frame"] == 50), "lon"] += 3.0  # vehicle 2 elsewhere at one moment
    tf = SourceTransform(np.eye(2), np.zeros(2))
    tr = _tracks(pd.concat([a, b]), {"a": tf, "b": tf})
    with pytest.raises(DataError, match=r"a and b hold the same moments .* disagree on vehicle 2 at frame 50"):
        find_links(tr, min_step=0.0)


def test_shifted_copies_are_linked_with_their_offset_and_grouped():
    a = synthetic_tracks(n_lanes=2, per_lane=3, seconds=10, recording="a")
    a["lon"] += 0.3 * np.sin(a["frame"] * 0.37 + a["vehicle_id"])  # not constant speed: steps differ
    b = a[a["frame"] >= 20].assign(recording="b", frame=lambda d: d["frame"] - 20, lat=lambda d: d["lat"] + 5)
    other = a.assign(recording="c", vehicle_id=a["vehicle_id"] + 100)
    tf = SourceTransform(np.eye(2), np.zeros(2))
    tr = _tracks(pd.concat([a, b, other]), {r: tf for r in "abc"})
    links = find_links(tr)
    assert len(links) == 1
    ln = links[0]
    assert (ln.a, ln.b, ln.frame_offset) == ("a", "b", 20) and ln.vehicles == 6
    np.testing.assert_allclose(ln.translation, (0.0, -5.0), atol=1e-6)
    assert group_recordings(["a", "b", "c"], links) == {"a": (0, 0), "b": (0, 20), "c": (1, 0)}



def test_among_many_recordings_that_share_step_values_only_the_copy_is_linked():
    """Sixty recordings whose vehicles (ids 1-6 in each) take their steps from one small pool of values, so
    every pair of recordings shares (vehicle id, step) keys by chance, and one of them a shifted copy of
    another: only the pairs sharing enough keys to hold a link are joined, and exactly the copy is found."""
    rng = np.random.default_rng(0)
    pool = rng.uniform(2.0, 3.0, 40).round(3)
    parts = []
    for r in range(60):
        for v in range(1, 7):
            lon = np.cumsum(rng.choice(pool, 80))
            parts.append(pd.DataFrame({"recording": f"r{r:02d}", "vehicle_id": v, "frame": np.arange(80),
                                       "lon": lon, "lat": 3.0 * v, "lane": 1, "length": 4.5, "width": 1.8,
                                       "vclass": 2}))
    df = pd.concat(parts, ignore_index=True)
    copy = df[(df["recording"] == "r07") & (df["frame"] >= 15)].assign(recording="r41", frame=lambda d: d["frame"] - 15)
    df = pd.concat([df[df["recording"] != "r41"], copy], ignore_index=True)
    tf = SourceTransform(np.eye(2), np.zeros(2))
    links = find_links(_tracks(df, {f"r{r:02d}": tf for r in range(60)}))
    assert [(ln.a, ln.b, ln.frame_offset, ln.vehicles) for ln in links] == [("r07", "r41", 15, 6)]


def test_recordings_with_equal_steps_by_chance_are_not_joined_pair_by_pair(monkeypatch):
    """highD-like recordings (ids 1..30 restarting in every file, positions with 2 decimals, smooth speeds)
    share many (vehicle id, step) keys by chance, at scattered time offsets: only a pair with enough
    vehicles equal at one offset is joined (the copy), not every pair sharing keys (quadratic in files)."""
    from gstcn.data import overlap

    rng = np.random.default_rng(0)
    parts = []
    for r in range(40):
        for v in range(1, 31):
            speed = rng.uniform(20, 35) + np.cumsum(rng.normal(0, 0.05, 200))
            parts.append(pd.DataFrame({
                "recording": f"r{r:02d}", "vehicle_id": v, "frame": np.arange(200),
                "lon": np.round(np.cumsum(speed * 0.1), 2),
                "lat": np.round(3.5 * (v % 3) + np.cumsum(rng.normal(0, 0.003, 200)), 2),
                "lane": 1, "length": 4.5, "width": 1.8, "vclass": 2}))
    df = pd.concat(parts, ignore_index=True)
    copy = df[(df["recording"] == "r03") & (df["frame"] >= 40)].assign(recording="r30", frame=lambda d: d["frame"] - 40)
    df = pd.concat([df[df["recording"] != "r30"], copy], ignore_index=True)
    joined = []
    real_link = overlap._link
    monkeypatch.setattr(overlap, "_link", lambda m, a, b, *rest: joined.append((a, b)) or real_link(m, a, b, *rest))
    tf = SourceTransform(np.eye(2), np.zeros(2))
    links = find_links(_tracks(df, {f"r{r:02d}": tf for r in range(40)}))
    assert [(ln.a, ln.b, ln.frame_offset) for ln in links] == [("r03", "r30", 40)] and links[0].vehicles > 20
    assert joined == [("r03", "r30")]
    # counted in chunks of a few pairs of rows (memory follows the chunk): the same pairs
    monkeypatch.setattr(overlap, "CANDIDATE_CHUNK", 7)
    joined.clear()
    again = find_links(_tracks(df, {f"r{r:02d}": tf for r in range(40)}))
    assert [ln.to_dict() for ln in again] == [ln.to_dict() for ln in links] and joined == [("r03", "r30")]

def test_recordings_that_share_no_step_have_no_link():
    """Two sites' files (no vehicle id in both, as MONA-East and MONA-Merge read together): nothing to join."""
    a = synthetic_tracks(n_lanes=2, per_lane=3, seconds=10, recording="a")
    a["lon"] += 0.3 * np.sin(a["frame"] * 0.37 + a["vehicle_id"])
    b = a.assign(recording="b", vehicle_id=a["vehicle_id"] + 100)
    tf = SourceTransform(np.eye(2), np.zeros(2))
    assert find_links(_tracks(pd.concat([a, b]), {"a": tf, "b": tf})) == []


def test_recordings_sampled_at_5hz_are_linked_too():
    a = synthetic_tracks(n_lanes=2, per_lane=3, seconds=10, recording="a")
    a["lon"] += 0.3 * np.sin(a["frame"] * 0.37 + a["vehicle_id"])
    a = a[a["frame"] % 2 == 0]  # 5 Hz on the 10 Hz frame grid (MONA)
    b = a[a["frame"] >= 20].assign(recording="b", frame=lambda d: d["frame"] - 20)
    tf = SourceTransform(np.eye(2), np.zeros(2))
    links = find_links(_tracks(pd.concat([a, b]), {"a": tf, "b": tf}))
    assert [(ln.a, ln.b, ln.frame_offset) for ln in links] == [("a", "b", 20)]


def test_three_copies_of_one_file_stay_three_recordings(tmp_path):
    from gstcn.data.ngsim import write_ngsim
    from gstcn.data.sources import load_tracks

    write_ngsim(synthetic_tracks(seconds=9), tmp_path / "x.txt", layout="txt")
    t = load_tracks([tmp_path / "x.txt"] * 3)
    assert len(t.recordings) == 3 and not t.df.duplicated(["recording", "vehicle_id", "frame"]).any()
