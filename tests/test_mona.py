"""CommonRoad at other rates and with both directions of travel: MONA (Munich), and the rate in one place."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from conftest import COMMONROAD_DIR, SHARED_DATA, need
from gstcn.data.commonroad import read_commonroad
from gstcn.data.prepare import prepare, summarize
from gstcn.data.scenes import SceneConfig, SceneDataset, SplitConfig, build_scenes
from gstcn.data.sources import joined_source, load_tracks, reads_lanelets, source_kinds
from gstcn.data.tracks import LANE_NUMBERINGS, ROAD_FRAMES, to_frame_grid

MONA_EAST = SHARED_DATA / "mona-munich-commonroad" / "east"
MONA_MERGE = SHARED_DATA / "mona-munich-commonroad" / "merge"
US101_FILE = COMMONROAD_DIR / "USA_US101-13_1_T-1.xml"


@pytest.fixture(scope="module")
def east():
    return load_tracks([need(MONA_EAST)])


def test_consecutive_mona_files_join_into_one_recording_per_direction(east):
    assert east.recordings == ["C-DEU_MONAEast-2#0", "C-DEU_MONAEast-2#1"]
    assert east.report["files"] == 30 and east.report["duplicate_rows_dropped"] == 0
    assert set(east.sites.values()) == {"C-DEU_MONAEast"}
    df = east.df
    assert not df.duplicated(["recording", "vehicle_id", "frame"]).any()
    # native 5 Hz on the 10 Hz frame grid, global steps 0..2399 of the 8-minute recording, no gaps inside a
    # vehicle's track, also where it crosses from one file into the next (every 80 steps)
    assert df["frame"].min() == 0 and df["frame"].max() == 2 * 2399
    steps = df.groupby(["recording", "vehicle_id"])["frame"].diff().dropna()
    assert (steps == 2).all()
    crossing = df.groupby(["recording", "vehicle_id"])["frame"].agg(["min", "max"])
    assert ((crossing["min"] // 160) != (crossing["max"] // 160)).sum() > 100
    assert {1, 2, 3} <= set(df["vclass"].unique())  # motorcycles, cars, trucks and buses



def test_a_file_whose_last_steps_hold_no_vehicle_still_joins_its_neighbours(tmp_path):
    """A file's global steps come from its name (C-DEU_MONAEast-2_1120_T-1199: steps 1120..1199; the first
    file 1_T-79: 0..79), not from its last step: with its last steps empty (sparse traffic) a middle file and
    a first file still join the others, every point keeps its global frame and position, and nothing but
    the emptied steps' points is lost."""
    def trimmed(files, which, cut, name):
        """The files copied to tmp_path/name/orig and .../trim, the trimmed one without its steps >= cut."""
        for d in ("orig", "trim"):
            (tmp_path / name / d).mkdir(parents=True)
        for i, f in enumerate(files):
            (tmp_path / name / "orig" / f.name).write_bytes(f.read_bytes())
            tree = ET.parse(f)
            for obs in tree.getroot().findall("dynamicObstacle") if i == which else []:
                if int(obs.find("initialState").find("time").find("exact").text) >= cut:
                    tree.getroot().remove(obs)
                    continue
                tr = obs.find("trajectory")
                for st in [] if tr is None else list(tr.findall("state")):
                    if int(st.find("time").find("exact").text) >= cut:
                        tr.remove(st)
                if tr is not None and not tr.findall("state"):
                    obs.remove(tr)
            tree.write(tmp_path / name / "trim" / f.name, encoding="utf-8", xml_declaration=True)
        a, b = load_tracks([tmp_path / name / "orig"]), load_tracks([tmp_path / name / "trim"])
        assert b.recordings == a.recordings == ["C-DEU_MONAEast-2#0", "C-DEU_MONAEast-2#1"]
        key = ["recording", "vehicle_id", "frame"]
        both = a.df.merge(b.df, on=key, how="left", indicator=True, suffixes=("", "_trim"))
        kept = both[both["_merge"] == "both"]
        np.testing.assert_array_equal(kept[["lon", "lat"]], kept[["lon_trim", "lat_trim"]])  # the same moments
        return set((both.loc[both["_merge"] == "left_only", "frame"] // 2).unique())  # lost global steps

    east = need(MONA_EAST)
    middle = sorted(east.glob("*.xml"))[:3]  # 1040_T-1119, 1120_T-1199, 1200_T-1279
    assert trimmed(middle, 1, 78, "middle") == {1120 + 78, 1120 + 79}  # frames: the 10 Hz grid
    # a recording's first file is named 1_T-79 but holds steps 0..79
    first = [east / "C-DEU_MONAEast-2_1_T-79.xml", east / "C-DEU_MONAEast-2_80_T-159.xml"]
    assert trimmed(first, 0, 77, "first") == {77, 78, 79}


def test_names_that_are_no_range_of_the_files_steps_are_not_joined(tmp_path):
    """Two copies of one file named HD-1_1_T-200 and HD-1_3_T-200 (user-made names in the consecutive-file
    pattern whose steps 0..79 do not fill either range) stay two recordings each, not joined 3 steps apart."""
    f = need(MONA_EAST) / "C-DEU_MONAEast-2_1040_T-1119.xml"
    for name in ("HD-1_1_T-200", "HD-1_3_T-200"):
        (tmp_path / f"{name}.xml").write_bytes(f.read_bytes())
    t = load_tracks([tmp_path])
    assert len(t.recordings) == 4 and t.report["duplicate_rows_dropped"] == 0

def test_each_direction_travels_along_its_own_road_frame(east):
    for rec, g in east.df.groupby("recording"):
        first = g.sort_values("frame").groupby("vehicle_id").first()
        last = g.sort_values("frame").groupby("vehicle_id").last()
        moved = (last["lon"] - first["lon"])[(last["frame"] - first["frame"]) >= 20]  # seen for 2 s or more
        assert (moved > 0).mean() > 0.97, rec  # lon grows in the direction of travel of this carriageway


def test_scenes_hold_one_direction_only(east):
    ds = build_scenes(east, SceneConfig())
    g = ds.gather(np.arange(0, len(ds), 7))
    rec_of_members = np.where(g["veh_mask"], ds.trk_rec[g["track"].clip(min=0)], -1)
    scene_rec = ds.sc_rec[np.arange(0, len(ds), 7)]
    assert ((rec_of_members == scene_rec[:, None]) | ~g["veh_mask"]).all()
    assert len(ds) > 5000 and set(ds.sc_rec.tolist()) == {0, 1}


def _at_5hz(src, dst):
    """The same CommonRoad file at 5 Hz: every second state, timeStepSize 0.2."""
    tree = ET.parse(src)
    root = tree.getroot()
    root.set("timeStepSize", "0.2")
    for obs in root.iter("dynamicObstacle"):
        traj = obs.find("trajectory")
        for st in list(traj):
            t = int(st.find("time/exact").text)
            if t % 2:
                traj.remove(st)
            else:
                st.find("time/exact").text = str(t // 2)
    tree.write(dst)


def test_5hz_input_gives_the_same_windows_as_the_same_data_at_10hz(tmp_path):
    _at_5hz(need(US101_FILE), tmp_path / "USA_US101-13_1_T-1.xml")
    a, b = read_commonroad(US101_FILE), read_commonroad(tmp_path / "USA_US101-13_1_T-1.xml")
    assert b.report["source_time_step_s"] == 0.2
    da, db = build_scenes(a, SceneConfig()), build_scenes(b, SceneConfig())
    assert len(da) == len(db) > 0
    np.testing.assert_array_equal(da.sc_t0, db.sc_t0)
    ga, gb = da.gather(np.arange(len(da))), db.gather(np.arange(len(db)))
    for k in ("hist_mask", "fut_mask", "veh_mask"):
        np.testing.assert_array_equal(ga[k], gb[k])
    np.testing.assert_allclose(np.nan_to_num(ga["hist"]), np.nan_to_num(gb["hist"]), atol=1e-9)
    np.testing.assert_allclose(np.nan_to_num(ga["fut"]), np.nan_to_num(gb["fut"]), atol=1e-9)


def test_rates_are_brought_to_the_10hz_frames_in_one_place():
    vid = np.zeros(26, np.int64)
    t = np.arange(26)  # 25 Hz steps over 1 s, moving 20 m/s
    v, f, xy, _ = to_frame_grid(vid, t, 0.04, np.stack([20 * t * 0.04, np.zeros(26)], -1), "x")
    np.testing.assert_array_equal(f, np.arange(11))
    np.testing.assert_allclose(xy[:, 0], 2.0 * np.arange(11), atol=1e-9)
    _, f, _, keep = to_frame_grid(vid[:21], np.arange(21), 0.05, np.zeros((21, 2)), "x")  # 20 Hz: every other
    np.testing.assert_array_equal(f, np.arange(11))
    # a hole in a 25 Hz track (steps 8-17 missing: no sample from 0.28 to 0.72 s) leaves frames 3-7 missing,
    # as a 10 Hz source's would, instead of a straight line across it; the others lie between consecutive samples
    hole = (t < 8) | (t > 17)
    _, f, xy, _ = to_frame_grid(vid[hole], t[hole], 0.04, np.stack([20 * t * 0.04, np.zeros(26)], -1)[hole], "x")
    np.testing.assert_array_equal(f, [0, 1, 2, 8, 9, 10])
    np.testing.assert_allclose(xy[:, 0], 2.0 * f, atol=1e-9)
    with pytest.raises(ValueError, match="too coarse"):
        to_frame_grid(vid, t, 1.0, np.zeros((26, 2)), "slow.xml")


def test_bad_commonroad_rates_and_roads_are_clear_errors(tmp_path):
    tree = ET.parse(need(US101_FILE))
    tree.getroot().set("timeStepSize", "1.0")
    tree.write(tmp_path / "slow.xml")
    with pytest.raises(ValueError, match=r"slow.xml: time step 1.0 s .* too coarse"):
        read_commonroad(tmp_path / "slow.xml")
    tree = ET.parse(US101_FILE)
    root = tree.getroot()
    for ll in list(root.iter("lanelet")):
        root.remove(ll)
    tree.write(tmp_path / "noroad.xml")
    with pytest.raises(ValueError, match="noroad.xml: the scenario has no lanelets"):
        read_commonroad(tmp_path / "noroad.xml")


def test_a_site_can_be_held_out_whole_for_testing(tmp_path):
    need(MONA_EAST)
    us101 = sorted(need(COMMONROAD_DIR).glob("*.xml"))[:6]  # enough for train > val > 0, a third of the time of 18
    ds = prepare(us101 + [sorted(MONA_EAST.glob("*.xml"))[0]], split_cfg=SplitConfig(test_sites=("C-DEU_MONAEast",)))
    per_site = summarize(ds)["scenes_per_site"]
    assert per_site["C-DEU_MONAEast"]["train"] == per_site["C-DEU_MONAEast"]["val"] == 0
    assert per_site["C-DEU_MONAEast"]["test"] > 0
    assert per_site["USA_US101"]["test"] == 0 and per_site["USA_US101"]["train"] > per_site["USA_US101"]["val"] > 0
    with pytest.raises(ValueError, match="not in the data"):
        prepare([US101_FILE], split_cfg=SplitConfig(test_sites=("nowhere",)))


def test_mona_merge_gives_training_scenes_with_a_shorter_centre_future(east):
    """MONA-Merge's tracks are mostly shorter than 3 s + 5 s (shared/data/README.md): the whole window gives a
    handful of scenes, a centre future of 1 s hundreds (docs/results/mona-merge). It is the section next to
    MONA-East, recorded at the same time with one numbering: about a hundred of its vehicles are East's."""
    need(MONA_MERGE)
    whole = prepare([MONA_MERGE], split_cfg=SplitConfig(fractions=(1, 0, 0)))
    short = prepare([MONA_MERGE], scene_cfg=SceneConfig(centre_future_seconds=1.0),
                    split_cfg=SplitConfig(fractions=(1, 0, 0)))
    assert len(whole) < 10 and len(short) > 500 and (short.split == 0).all()
    assert set(short.scene_sites()) == {"C-DEU_MONAMerge"}
    b = short.gather(np.arange(len(short)))
    centre = b["centre"]
    rows = np.arange(len(short))
    assert b["hist_mask"][rows, centre].all() and b["fut_mask"][rows, centre, :5].all()
    assert not b["fut_mask"][rows, centre, -1].all()  # many centres leave the section before 5 s
    shared = np.intersect1d(east.df["vehicle_id"].unique(), short.trk_vid)
    assert 80 <= len(shared) <= 110


def _without_links(src, dst):
    """A copy of a CommonRoad file whose lanelets carry no adjacency or successor information."""
    tree = ET.parse(src)
    for ll in tree.getroot().iter("lanelet"):
        for tag in ("adjacentLeft", "adjacentRight", "successor", "predecessor"):
            for e in ll.findall(tag):
                ll.remove(e)
    tree.write(dst)
    return dst


def test_lanelets_without_neighbours_or_links_give_one_direction_and_unknown_lanes(tmp_path):
    """Documented behaviour for a road whose lanelets carry no adjacency or successor information: every
    lanelet runs with the traffic, so there is one direction; numbered by their links (``lanes='lanelets'``)
    the lanes are unknown (0) and scene membership falls back to the lateral distance (by their geometry, the
    default, they are the lanes: the next test)."""
    t = read_commonroad(_without_links(need(US101_FILE), tmp_path / "bare.xml"), lanes="lanelets")
    assert t.recordings == ["bare"] and (t.df["lane"] == 0).all()
    assert len(build_scenes(t, SceneConfig())) > 0


def _label_jumps(df) -> int:
    """Consecutive samples of one vehicle whose lane labels differ by more than one lane (no driver does)."""
    df = df.sort_values(["recording", "vehicle_id", "frame"])
    same = (df["recording"].to_numpy()[1:] == df["recording"].to_numpy()[:-1]) & \
           (df["vehicle_id"].to_numpy()[1:] == df["vehicle_id"].to_numpy()[:-1])
    lane = df["lane"].to_numpy()
    known = same & (lane[1:] > 0) & (lane[:-1] > 0)
    return int((known & (np.abs(np.diff(lane)) > 1)).sum())


def test_lanes_from_the_lanelets_geometry_hold_where_their_links_do_not(tmp_path):
    """``lanes='geometry'`` numbers a point by the lanelets' left bounds at its lon in the road frame: on a
    US-101 file whose lanelets are linked it gives their numbers, with every link removed still the same
    numbers (the lanelets' own numbering then knows no lane), and on MONA, whose automatically labelled
    lanelets lack links along whole lanes and overlap, labels that do not jump lanes from one sample to the
    next where the lanelets' numbering does (docs/results/README.md, "The vehicle order")."""
    linked = read_commonroad(need(US101_FILE), lanes="lanelets")
    geo = read_commonroad(US101_FILE)  # the default
    assert (geo.df["lane"].to_numpy() == linked.df["lane"].to_numpy()).mean() > 0.99
    bare = read_commonroad(_without_links(US101_FILE, tmp_path / "bare.xml"), lanes="geometry")
    # a point is outside the lanelets by where it lies, not by whether its lanelet got a number
    assert bare.report["points_outside_lanelets"] == linked.report["points_outside_lanelets"] < 10
    assert (bare.df["lane"].to_numpy() == linked.df["lane"].to_numpy()).mean() > 0.99
    assert set(bare.df["lane"].unique()) == set(range(1, 7))
    files = sorted(need(MONA_EAST).glob("*.xml"))[:5]
    by_lanelets = load_tracks(files, lanes="lanelets")
    ds = prepare(files, split_cfg=SplitConfig(fractions=(1, 0, 0)))
    by_geometry = load_tracks(files)
    assert _label_jumps(by_lanelets.df) > 100 and _label_jumps(by_geometry.df) <= 5
    assert ds.meta["lanes"] == "geometry" and len(ds) > 0
    assert summarize(ds)["lanes"] == "geometry"  # several CommonRoad files: the summary still says so
    with pytest.raises(ValueError, match="unknown lane numbering 'nearest'"):
        read_commonroad(US101_FILE, lanes="nearest")


def test_several_sources_in_one_dataset_keep_their_sites(tmp_path, capsys):
    from conftest import weaving_tracks
    from gstcn.cli import main
    from gstcn.data.ngsim import write_ngsim

    write_ngsim(weaving_tracks(seconds=30.0), tmp_path / "simulated.txt", layout="txt")
    assert main(["prepare", str(tmp_path / "simulated.txt"), str(need(US101_FILE)), "--out", str(tmp_path / "d.npz"),
                 "--test-sites", "USA_US101", "--split", "random"]) == 0
    s = summarize(SceneDataset.load(tmp_path / "d.npz"))
    assert set(s["scenes_per_site"]) == {"simulated", "USA_US101"}
    assert s["scenes_per_site"]["USA_US101"]["train"] == 0 and s["scenes_per_site"]["simulated"]["test"] == 0
    # part of it came through the CommonRoad reader: the summary says how its lanelets were read
    assert (s["road_frame"], s["lanes"]) == (ROAD_FRAMES[0], LANE_NUMBERINGS[0])
    assert main(["train", "--data", str(tmp_path / "d.npz"), "--run", str(tmp_path / "r"), "--epochs", "1",
                 "--patience", "0"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(tmp_path / "r" / "checkpoints" / "best.ckpt"), "--data",
                 str(tmp_path / "d.npz"), "--by-site", "--samples", "0"]) == 0
    out = capsys.readouterr().out
    assert "| USA_US101 | GSTCN | mean | all |" in out and "| all | CV (Kalman) | mean | all |" in out


def test_reads_lanelets_names_the_commonroad_reader_among_the_sources():
    assert reads_lanelets("commonroad") and reads_lanelets("commonroad:/data/a.xml")
    assert reads_lanelets("commonroad;ngsim-txt (2 files)")  # several files, as load_tracks joins them
    assert reads_lanelets("commonroad (18 files)") and reads_lanelets("ngsim-txt;commonroad (3 files)")
    assert not reads_lanelets("ngsim-txt;ngsim-csv") and not reads_lanelets(None) and not reads_lanelets("")
    # the writer of the joined form and its reader agree
    assert joined_source(["commonroad:/d/a.xml", "ngsim-txt:/d/b.txt", "commonroad:/d/c.xml"]) \
        == "commonroad;ngsim-txt (3 files)"
    assert source_kinds(joined_source(["commonroad:/d/a.xml", "commonroad:/d/c.xml"])) == {"commonroad"}


def test_commonroads_notes_on_the_old_intersection_format_are_not_printed(caplog):
    """commonroad-io logs a warning per intersection link of the 2020a format it maps (25 lines for one
    MONA-East file, about 750 for the site, printed before the summary): dropped; the file reads as before."""
    import logging

    f = sorted(need(MONA_EAST).glob("*.xml"))[0]
    with caplog.at_level(logging.WARNING):
        t = read_commonroad(f)
    assert len(t.df) > 0
    assert not [r for r in caplog.records if "deprecated format" in r.getMessage()]
