"""NGSIM (both layouts) and CommonRoad readers: units, centres, layouts, bad input."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from conftest import partial_tracks, synthetic_tracks, weaving_tracks
from gstcn.cli import main
from gstcn.data.commonroad import read_commonroad
from gstcn.data.ngsim import TXT_COLUMNS, detect_layout, read_ngsim, write_ngsim
from gstcn.data.tracks import FEET
from gstcn.errors import DataError


def _txt_line(vid=1, frame=100, local_x=6.0, local_y=100.0, length=15.0, lane=1, gt0=1118846980000):
    vals = [vid, frame, 10, gt0 + 100 * frame, local_x, local_y, 0, 0, length, 6.0, 2, 30.0, 0.0, lane, 0, 0, 0, 0]
    return " ".join(str(v) for v in vals)


def test_units_and_centre_correction(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text(_txt_line(local_x=6.0, local_y=100.0, length=15.0) + "\n")
    df = read_ngsim(p).df
    assert df["lon"].iloc[0] == pytest.approx((100.0 - 7.5) * FEET)  # front bumper -> centre, feet -> m
    assert df["lat"].iloc[0] == pytest.approx(6.0 * FEET)
    assert df["length"].iloc[0] == pytest.approx(15.0 * FEET)
    assert df["lane"].iloc[0] == 1


def test_both_layouts_give_the_same_tracks(tmp_path):
    tr = partial_tracks(10)
    write_ngsim(tr, tmp_path / "a.txt", layout="txt")
    write_ngsim(tr, tmp_path / "b.csv", layout="csv", location="us-101")
    assert detect_layout(tmp_path / "a.txt") == "txt"
    assert detect_layout(tmp_path / "b.csv") == "csv"
    a, b = read_ngsim(tmp_path / "a.txt").df, read_ngsim(tmp_path / "b.csv").df
    assert len(a) == len(b) == len(tr.drop_duplicates(["vehicle_id", "frame"]))
    np.testing.assert_allclose(a[["lon", "lat"]], b[["lon", "lat"]], atol=1e-3)
    # the written feet round-trip back to the real metres (3 decimals of a foot)
    ref = tr.sort_values(["vehicle_id", "frame"]).reset_index(drop=True)
    np.testing.assert_allclose(a["lon"], ref["lon"], atol=2e-3)
    np.testing.assert_allclose(a["lat"], ref["lat"], atol=2e-3)


def test_csv_sites_unsorted_duplicates_and_restarting_ids(tmp_path):
    tr = partial_tracks(5)
    p1, p2 = tmp_path / "r1.csv", tmp_path / "r2.csv"
    write_ngsim(tr, p1, layout="csv", location="us-101", start_ms=1118846980000)
    write_ngsim(tr, p2, layout="csv", location="us-101", start_ms=1118848000000)  # same ids, other recording
    a, b = pd.read_csv(p1), pd.read_csv(p2)
    other = a.head(50).copy()
    other["Location"] = "i-80"
    moved = a.iloc[30:40].assign(Local_X=lambda d: d["Local_X"] + 2.0)  # same key, another position
    merged = pd.concat([a, b, a.head(30), moved, other]).sample(frac=1.0, random_state=0)  # unsorted + duplicates
    merged.to_csv(tmp_path / "all.csv", index=False)
    t = read_ngsim(tmp_path / "all.csv", location="us-101")
    assert len(t.recordings) == 2  # vehicle ids restart per original file: kept apart by start time
    assert t.report["duplicate_rows_dropped"] == 40 and t.report["duplicate_rows_conflicting"] == 10
    assert len(t.df) == 2 * len(a)
    d = t.df
    assert (d.groupby(["recording", "vehicle_id"])["frame"].diff().dropna() > 0).all()  # sorted
    assert len(read_ngsim(tmp_path / "all.csv", location="i-80").df) == 50


@pytest.mark.parametrize("content,expect", [
    ("", "empty"),
    ("1 2 3\n4 5 6\n", "unknown layout"),
    ("a,b,c\n1,2,3\n", "unknown layout"),
    ("Vehicle_ID,Frame_ID,Local_X\n1,2,3\n", r"lacks the column\(s\) \[.Global_Time., .Local_Y."),
])
def test_bad_layouts(tmp_path, content, expect):
    p = tmp_path / "bad.txt"
    p.write_text(content)
    with pytest.raises(ValueError, match=expect) as e:
        read_ngsim(p)
    assert str(p) in str(e.value)


def test_missing_column_non_numeric_and_nan(tmp_path):
    tr = partial_tracks(2)
    write_ngsim(tr, tmp_path / "ok.csv", layout="csv")
    df = pd.read_csv(tmp_path / "ok.csv")
    df.drop(columns=["Lane_ID"]).to_csv(tmp_path / "nolane.csv", index=False)
    with pytest.raises(ValueError, match=r"missing column.*Lane_ID"):
        read_ngsim(tmp_path / "nolane.csv")
    bad = df.astype({"Local_Y": object})
    bad.loc[7, "Local_Y"] = "12.x"
    bad.to_csv(tmp_path / "text.csv", index=False)
    with pytest.raises(ValueError, match=r"line 9: field Local_Y is not a number: '12.x'"):
        read_ngsim(tmp_path / "text.csv")
    nan = df.copy()
    nan.loc[3, "Local_X"] = np.nan
    nan.to_csv(tmp_path / "nan.csv", index=False)
    with pytest.raises(ValueError, match=r"line 5: field Local_X is empty or NaN"):
        read_ngsim(tmp_path / "nan.csv")
    lines = [_txt_line(frame=f) for f in range(5)]
    lines[2] = lines[2].replace(" 100.0 ", " nan ")
    (tmp_path / "nan.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"nan.txt: line 3: field Local_Y is empty or NaN"):
        read_ngsim(tmp_path / "nan.txt")


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    p = tmp_path / "empty.txt"
    p.write_text("")
    assert main(["prepare", str(p), "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert "empty.txt: file is empty" in err and "Traceback" not in err


def test_txt_has_18_columns():
    assert len(TXT_COLUMNS) == 18


@pytest.mark.parametrize("road_frame", ["rigid", "frenet"])
def test_commonroad_round_trip(commonroad_dir, road_frame):
    from commonroad.common.file_reader import CommonRoadFileReader

    f = commonroad_dir / "USA_US101-10_1_T-1.xml"
    t = read_commonroad(f, road_frame=road_frame)
    tf = t.transforms[f.stem]
    scen, _ = CommonRoadFileReader(str(f)).open()
    obs = scen.dynamic_obstacles[3]
    raw = np.array([s.position for s in [obs.initial_state] + list(obs.prediction.trajectory.state_list)])
    mine = t.df[t.df["vehicle_id"] == obs.obstacle_id].sort_values("frame")
    back = tf.road_to_source(mine[["lon", "lat"]].to_numpy())
    np.testing.assert_allclose(back, raw, atol=1e-9)  # map back to the source coordinates exactly
    # road frame: vehicles move forward in lon, lanes are numbered left (small lat) to right
    d = t.df
    dlon = d.groupby("vehicle_id")["lon"].agg(lambda s: s.iloc[-1] - s.iloc[0])
    assert (dlon > 0).mean() > 0.95
    lane_lat = d[d["lane"] > 0].groupby("lane")["lat"].median()
    # lanes with left/right neighbours go left to right (lane 7, the isolated ramp lanelet upstream of
    # lane 6, lies at lane 6's lat along the lanes)
    assert lane_lat.loc[1:6].is_monotonic_increasing
    if road_frame != "rigid":
        return  # the lane-aligned frame: tests/test_frenet.py
    # rotation preserves distances
    p = raw[:2]
    assert np.linalg.norm(np.diff(tf.source_to_road(p), axis=0)) == pytest.approx(np.linalg.norm(np.diff(p, axis=0)))
    cov = np.array([[4.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(np.linalg.eigvalsh(tf.cov_to_source(cov)), np.linalg.eigvalsh(cov))



def test_trajectories_off_the_map_or_against_the_frame_are_refused(commonroad_dir, tmp_path):
    """Two conversions gone wrong that every number check passes: obstacles 300 m off the lanelets (another
    origin: no point would have a lane), and a road frame holding traffic of both directions (half the
    vehicles drive with lon falling: oncoming traffic would be neighbours in the same lanes). Each is an
    error naming the file; the file as published reads."""
    import xml.etree.ElementTree as ET

    f = commonroad_dir / "USA_US101-10_1_T-1.xml"
    tree = ET.parse(f)
    for obs in tree.getroot().iter("dynamicObstacle"):
        for y in obs.iter("y"):
            y.text = str(float(y.text) + 300.0)
    tree.write(tmp_path / "offmap.xml", encoding="utf-8", xml_declaration=True)
    with pytest.raises(ValueError, match=r"offmap\.xml: 100% of the obstacles' points lie outside every lanelet"):
        read_commonroad(tmp_path / "offmap.xml")
    write_ngsim(weaving_tracks(seconds=20), tmp_path / "ok.txt", layout="txt")
    df = _ngsim_rows(tmp_path / "ok.txt")
    back = df["Vehicle_ID"] % 2 == 0  # every second vehicle drives the other way along Local_Y
    df.loc[back, "Local_Y"] = 5000 - df.loc[back, "Local_Y"]
    _write_rows(df, tmp_path / "twoway.txt")
    with pytest.raises(ValueError, match=r"twoway\.txt: recording twoway: \d+ of \d+ moving vehicles \(\d+%\) drive "
                                         r"against the road frame's direction"):
        read_ngsim(tmp_path / "twoway.txt")
    two = _ngsim_rows(tmp_path / "ok.txt")
    few = two["Vehicle_ID"].isin(sorted(two["Vehicle_ID"].unique())[:2])  # two vehicles: a tracker's error
    two.loc[few, "Local_Y"] = 5000 - two.loc[few, "Local_Y"]
    _write_rows(two, tmp_path / "two.txt")
    assert len(read_ngsim(tmp_path / "two.txt").df) == len(read_ngsim(tmp_path / "ok.txt").df)
    assert len(read_ngsim(tmp_path / "ok.txt").df) and len(read_commonroad(f).df)


@pytest.mark.parametrize("kind", ["pedestrian", "roadBoundary", "constructionZone"])
def test_a_pedestrian_obstacle_is_no_vehicle(commonroad_dir, tmp_path, kind):
    """CommonRoad files of other datasets (inD-style) hold pedestrians (and the like) among the dynamic
    obstacles: they are left out of the traffic and counted, not read as cars."""
    import xml.etree.ElementTree as ET

    f = commonroad_dir / "USA_US101-10_1_T-1.xml"
    tree = ET.parse(f)
    obs = tree.getroot().find("dynamicObstacle")
    obs.find("type").text = kind
    tree.write(tmp_path / "ped.xml", encoding="utf-8", xml_declaration=True)
    a, b = read_commonroad(f), read_commonroad(tmp_path / "ped.xml")
    pid = int(obs.get("id"))
    assert pid in set(a.df["vehicle_id"]) and pid not in set(b.df["vehicle_id"])
    assert len(b.df) == len(a.df[a.df["vehicle_id"] != pid])
    assert b.report["obstacles_not_vehicles_left_out"] == 1 and a.report["obstacles_not_vehicles_left_out"] == 0

def test_commonroad_bad_file(tmp_path):
    p = tmp_path / "broken.xml"
    p.write_text("<commonRoad><oops")
    with pytest.raises(ValueError, match="broken.xml"):
        read_commonroad(p)


def test_compressed_bom_quoted_header_and_blank_lines_are_read_like_the_plain_file(tmp_path):
    """NGSIM ships .txt.gz / .csv.gz; editors add a UTF-8 BOM, quote the header, leave whitespace lines."""
    import gzip

    tr = partial_tracks(3)
    write_ngsim(tr, tmp_path / "a.txt", layout="txt")
    write_ngsim(tr, tmp_path / "b.csv", layout="csv", location="us-101")
    ref_txt, ref_csv = read_ngsim(tmp_path / "a.txt").df, read_ngsim(tmp_path / "b.csv").df
    (tmp_path / "a.txt.gz").write_bytes(gzip.compress((tmp_path / "a.txt").read_bytes()))
    (tmp_path / "b.csv.gz").write_bytes(gzip.compress((tmp_path / "b.csv").read_bytes()))
    lines = (tmp_path / "b.csv").read_text().splitlines()
    header = ",".join(f'"{h}"' for h in lines[0].split(","))
    (tmp_path / "c.csv").write_bytes(b"\xef\xbb\xbf" + "\n".join([header] + lines[1:5] + ["   "] + lines[5:]).encode())
    pd.testing.assert_frame_equal(read_ngsim(tmp_path / "a.txt.gz").df, ref_txt)
    pd.testing.assert_frame_equal(read_ngsim(tmp_path / "b.csv.gz").df, ref_csv)
    pd.testing.assert_frame_equal(read_ngsim(tmp_path / "c.csv").df, ref_csv)
    assert set(read_ngsim(tmp_path / "a.txt.gz").sites.values()) == {"a"}  # the site name drops both extensions
    # a folder with compressed files is read by `gstcn prepare`
    from gstcn.data.sources import expand_paths

    d = tmp_path / "gz"
    d.mkdir()
    (d / "a.txt.gz").write_bytes((tmp_path / "a.txt.gz").read_bytes())
    assert expand_paths([d]) == [d / "a.txt.gz"]


def test_a_folder_is_searched_with_its_subfolders(tmp_path):
    """A dataset's root (MONA's holds one folder per site) reads every file below it, in path order; hidden
    folders and files (a .git, an editor's checkpoints) and files no reader takes are left out."""
    from gstcn.data.sources import expand_paths, load_tracks

    df = synthetic_tracks(n_lanes=2, per_lane=3, seconds=10)
    for sub in ("site-b", "site-a", "site-a/late", ".hidden"):
        (tmp_path / sub).mkdir()
    write_ngsim(df, tmp_path / "site-b" / "x.txt", layout="txt")
    write_ngsim(df.assign(vehicle_id=df["vehicle_id"] + 100), tmp_path / "site-a" / "y.txt", layout="txt")
    write_ngsim(df, tmp_path / "site-a" / "late" / "z.txt", layout="txt")
    write_ngsim(df, tmp_path / ".hidden" / "w.txt", layout="txt")
    write_ngsim(df, tmp_path / "site-b" / ".v.txt", layout="txt")
    (tmp_path / "site-a" / "notes.md").write_text("not data")
    assert expand_paths([tmp_path]) == [tmp_path / "site-a" / "late" / "z.txt", tmp_path / "site-a" / "y.txt",
                                        tmp_path / "site-b" / "x.txt"]
    assert set(load_tracks([tmp_path]).sites.values()) == {"x", "y", "z"}
    (tmp_path / "empty" / "deeper").mkdir(parents=True)
    with pytest.raises(DataError, match="empty: folder .* holds no file a reader takes"):
        expand_paths([tmp_path / "empty"])



def _ngsim_rows(path):
    """The 18 whitespace columns of a text file as a frame (for tests that perturb single fields)."""
    return pd.read_csv(path, sep=r"\s+", header=None, names=TXT_COLUMNS)


def _write_rows(df, path):
    path.write_text("\n".join(" ".join(str(v) for v in r) for r in df.itertuples(index=False)) + "\n")


def test_a_file_in_metres_or_with_another_rate_is_refused_by_name(tmp_path):
    """Every value of a metric copy is in range, all 3.3 times too small (7 m/s freeway speeds); a
    Global_Time of 0, in seconds or at 25 Hz makes every frame a recording of its own. Both are refused,
    naming the file and what was found."""
    write_ngsim(weaving_tracks(seconds=20), tmp_path / "ok.txt", layout="txt")
    df = _ngsim_rows(tmp_path / "ok.txt")
    m = df.copy()
    for c in ("Local_X", "Local_Y", "v_Length", "v_Width"):
        m[c] = (m[c] * FEET).round(3)
    _write_rows(m, tmp_path / "metres.txt")
    with pytest.raises(ValueError, match=r"metres\.txt: the vehicles' median v_Length is 4\.\d+, a car's length "
                                         r"in metres"):
        read_ngsim(tmp_path / "metres.txt")
    t0, f0 = df["Global_Time"].iloc[0], df["Frame_ID"].iloc[0]
    for name, gt, ms in (("zero", 0 * df["Global_Time"], 0), ("hz25", t0 + 40 * (df["Frame_ID"] - f0), 40)):
        _write_rows(df.assign(Global_Time=gt), tmp_path / f"{name}.txt")
        with pytest.raises(ValueError, match=rf"{name}\.txt: field Global_Time advances {ms} ms per Frame_ID"):
            read_ngsim(tmp_path / f"{name}.txt")


def test_a_millisecond_of_jitter_in_global_time_keeps_one_recording(tmp_path):
    """Global_Time written as int(seconds * 1000) is off by a millisecond here and there: the start time it
    gives (Global_Time - 100 ms x Frame_ID) must still name one recording, not deal the rows of every track
    into several (each rebuilt from a third of its points, the copies split apart as if other traffic)."""
    write_ngsim(weaving_tracks(seconds=20), tmp_path / "ok.txt", layout="txt")
    df = _ngsim_rows(tmp_path / "ok.txt")
    rng = np.random.default_rng(0)
    _write_rows(df.assign(Global_Time=df["Global_Time"] + rng.integers(-1, 2, len(df))), tmp_path / "jitter.txt")
    a, b = read_ngsim(tmp_path / "ok.txt").df, read_ngsim(tmp_path / "jitter.txt").df
    assert b["recording"].nunique() == 1 and len(b) == len(a)
    np.testing.assert_allclose(b[["lon", "lat"]], a[["lon", "lat"]])


def test_the_us_dot_csv_periods_and_its_arterial_sites(tmp_path):
    """Two 15-minute periods in one CSV restart Frame_ID and reuse vehicle ids: two recordings, not a rate
    error from interleaved rows. An arterial Location (two-way, intersections) is refused by name, with the
    freeway sites to choose by --location; the freeway site alone reads."""
    tr = weaving_tracks(seconds=20)
    write_ngsim(tr, tmp_path / "p1.csv", layout="csv", location="us-101", start_ms=1118846980000)
    write_ngsim(tr, tmp_path / "p2.csv", layout="csv", location="us-101", start_ms=1118848000000)
    write_ngsim(tr, tmp_path / "lk.csv", layout="csv", location="lankershim", start_ms=1118846980000)
    head, *rows1 = (tmp_path / "p1.csv").read_text().splitlines()
    rows2 = (tmp_path / "p2.csv").read_text().splitlines()[1:]
    (tmp_path / "two.csv").write_text("\n".join([head] + rows1 + rows2) + "\n")
    t = read_ngsim(tmp_path / "two.csv")
    assert t.df["recording"].nunique() == 2 and len(t.df) == 2 * len(read_ngsim(tmp_path / "p1.csv").df)
    lk = (tmp_path / "lk.csv").read_text().splitlines()[1:]
    (tmp_path / "all.csv").write_text("\n".join([head] + rows1 + lk) + "\n")
    with pytest.raises(ValueError, match=r"all\.csv: Location lankershim: an arterial site.*--location with one of "
                                         r"the freeway sites \['us-101'\]"):
        read_ngsim(tmp_path / "all.csv")
    assert len(read_ngsim(tmp_path / "all.csv", location="US-101").df) == len(read_ngsim(tmp_path / "p1.csv").df)


def test_a_5hz_file_sampled_on_other_frames_per_vehicle_is_refused(tmp_path):
    """A 5 Hz copy made by keeping every second row of each vehicle puts some vehicles on odd frames only;
    the scenes read the even ones, so those vehicles would vanish from every scene without a word."""
    from gstcn.data.prepare import prepare
    from gstcn.data.scenes import SplitConfig

    write_ngsim(weaving_tracks(seconds=20), tmp_path / "ok.txt", layout="txt")
    df = _ngsim_rows(tmp_path / "ok.txt")
    _write_rows(df[df["Frame_ID"] % 2 == 0], tmp_path / "even.txt")
    _write_rows(df[(df["Frame_ID"] + df["Vehicle_ID"]) % 2 == 0], tmp_path / "mixed.txt")
    assert len(prepare([tmp_path / "even.txt"], split_cfg=SplitConfig(fractions=(1, 0, 0))))
    with pytest.raises(ValueError, match=r"mixed\.txt: \d+ of \d+ vehicles have no sample on the 5 Hz grid"):
        prepare([tmp_path / "mixed.txt"], split_cfg=SplitConfig(fractions=(1, 0, 0)))


def test_files_read_in_chunks_give_the_same_tracks_and_name_the_right_line(tmp_path, monkeypatch):
    """The readers parse CHUNK_ROWS rows at a time, each chunk cut to its columns (and with --location to its
    site) as it comes: the same tracks as one chunk, a blank line and a bad field in a late chunk named by the
    file's own line, and --location matching nothing names every site of the file."""
    import gstcn.data.ngsim as ngsim

    tr = weaving_tracks(seconds=20)
    write_ngsim(tr, tmp_path / "a.csv", layout="csv", location="us-101")
    write_ngsim(tr, tmp_path / "b.csv", layout="csv", location="i-80")
    head, *rows = (tmp_path / "a.csv").read_text().splitlines()
    other = (tmp_path / "b.csv").read_text().splitlines()[1:]
    (tmp_path / "both.csv").write_text("\n".join([head] + rows[:1000] + [""] + other + rows[1000:]) + "\n")
    whole = read_ngsim(tmp_path / "both.csv", location="us-101").df
    monkeypatch.setattr(ngsim, "CHUNK_ROWS", 97)
    np.testing.assert_array_equal(read_ngsim(tmp_path / "both.csv", location="us-101").df, whole)
    assert len(read_ngsim(tmp_path / "both.csv", location="i-80").df) == len(whole)
    with pytest.raises(ValueError, match=r"no rows with Location == 'peachtree'; locations present: "
                                         r"\['i-80', 'us-101'\]"):
        read_ngsim(tmp_path / "both.csv", location="peachtree")
    bad = [head] + rows[:1000] + [""] + other + rows[1000:]
    n = len(bad) - 5  # a late line (the blank one above counts)
    fields = bad[n - 1].split(",")
    fields[4] = "oops"  # Local_X
    bad[n - 1] = ",".join(fields)
    (tmp_path / "bad.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=rf"bad\.csv: line {n}: field Local_X is not a number: 'oops'"):
        read_ngsim(tmp_path / "bad.csv", location="us-101")


def test_files_streamed_in_small_blocks_read_and_name_lines_as_in_one_block(tmp_path, monkeypatch):
    """The readers stream the file (gunzipped, byte order mark and blank lines dropped) in blocks of
    BLOCK_BYTES instead of holding it whole: blocks that end inside a line, inside a run of blank lines or
    inside the byte order mark give the same tracks, and errors name the same line, as one block."""
    import gzip

    import gstcn.data.ngsim as ngsim

    write_ngsim(weaving_tracks(seconds=8), tmp_path / "a.csv", layout="csv", location="us-101")
    head, *rows = (tmp_path / "a.csv").read_text().splitlines()
    messy = [head, "", *rows[:40], "  \t", "", *rows[40:90], " ", *rows[90:]]
    text = "\ufeff" + "\r\n".join(messy)  # CRLF line ends, the last line without one
    (tmp_path / "m.csv").write_bytes(text.encode())
    (tmp_path / "m.csv.gz").write_bytes(gzip.compress(text.encode()))
    (tmp_path / "mac.csv").write_bytes(("\ufeff" + "\r".join(messy)).encode())  # bare CR, its first line long
    bad = list(messy)
    bad[len(bad) - 3] = bad[len(bad) - 3].replace(",", ",oops", 1)  # Frame_ID of a late line
    (tmp_path / "bad.csv").write_bytes("\r\n".join(bad).encode())
    ragged = list(messy)
    ragged[60] += ",1,2"
    (tmp_path / "ragged.csv").write_text("\n".join(ragged) + "\n")
    whole = read_ngsim(tmp_path / "a.csv").df
    for block in (ngsim.BLOCK_BYTES, 1, 2, 3, 7, 64, 1000):  # (3: a block of the byte order mark alone)
        monkeypatch.setattr(ngsim, "BLOCK_BYTES", block)
        for f in ("m.csv", "m.csv.gz", "mac.csv"):
            pd.testing.assert_frame_equal(read_ngsim(tmp_path / f).df, whole)
        with pytest.raises(DataError, match=rf"bad\.csv: line {len(bad) - 2}: field Frame_ID is not a number"):
            read_ngsim(tmp_path / "bad.csv")
        with pytest.raises(DataError, match=r"ragged\.csv: malformed line: .*line 61, saw 27"):
            read_ngsim(tmp_path / "ragged.csv")


def test_the_original_columns_with_a_header_row_read_as_the_text_file(tmp_path):
    """A common mirror of NGSIM: the 18 original columns as a CSV with a header row and no Location. It reads
    as the text file does (one site, named by the file); a header lacking a column the readers need is an
    error naming it."""
    for d in ("t", "c"):
        (tmp_path / d).mkdir()
    write_ngsim(weaving_tracks(seconds=20), tmp_path / "t" / "a.txt", layout="txt")
    df = _ngsim_rows(tmp_path / "t" / "a.txt")
    df.to_csv(tmp_path / "c" / "a.csv", index=False)
    assert detect_layout(tmp_path / "c" / "a.csv") == "csv"
    a, b = read_ngsim(tmp_path / "t" / "a.txt"), read_ngsim(tmp_path / "c" / "a.csv")
    pd.testing.assert_frame_equal(a.df, b.df)
    assert a.sites == b.sites == {"a": "a"}
    with pytest.raises(ValueError, match=r"a\.txt: --location 'us-101' selects rows of a US DOT CSV"):
        read_ngsim(tmp_path / "t" / "a.txt", location="us-101")  # not silently ignored
    df.drop(columns="Lane_ID").to_csv(tmp_path / "nolane.csv", index=False)
    with pytest.raises(ValueError, match=r"nolane\.csv: CSV header lacks the column\(s\) \['Lane_ID'\]"):
        read_ngsim(tmp_path / "nolane.csv")

def test_a_ragged_line_is_an_error_naming_the_file(tmp_path):
    p = tmp_path / "r.csv"
    write_ngsim(partial_tracks(2), tmp_path / "ok.csv", layout="csv", location="us-101")
    lines = (tmp_path / "ok.csv").read_text().splitlines()
    lines[3] = lines[3] + ",1,2,3"
    p.write_text("\n".join(lines))
    with pytest.raises(ValueError, match=r"r\.csv: malformed line"):
        read_ngsim(p)


def test_per_vehicle_files_with_jittered_start_times_are_one_recording(tmp_path):
    """The per-vehicle layout names its recording by the original file's start time (Global_Time - 100 ms x
    Frame_ID) too: a millisecond of jitter within a file must not deal its rows into several recordings, nor
    one between two files of the same 15 minutes keep their vehicles apart (they are each other's traffic)."""
    from conftest import PARTIAL_DIR, need
    from gstcn.data.sources import load_tracks

    files = sorted(need(PARTIAL_DIR).glob("*.csv"))[:3]
    for f in files:
        (tmp_path / "ok").mkdir(exist_ok=True)
        (tmp_path / "ok" / f.name).write_bytes(f.read_bytes())
    rng = np.random.default_rng(0)
    (tmp_path / "jitter").mkdir()
    for k, f in enumerate(files):
        df = pd.read_csv(f)
        gt = df["Global_Time"] + (rng.integers(-1, 2, len(df)) if k == 0 else k)  # rows jitter; files offset 1, 2 ms
        df.assign(Global_Time=gt).to_csv(tmp_path / "jitter" / f.name, index=False)
    a, b = load_tracks([tmp_path / "ok"]).df, load_tracks([tmp_path / "jitter"]).df
    assert a["recording"].nunique() == 1
    assert b["recording"].nunique() == 1 and len(b) == len(a)
    np.testing.assert_allclose(b[["lon", "lat"]], a[["lon", "lat"]])


def test_a_file_named_with_an_at_sign_reads(tmp_path):
    """Recordings are named "<site>@<start>": a site (a file's name) holding an "@" is still one site."""
    write_ngsim(weaving_tracks(seconds=10), tmp_path / "a@b.txt", layout="txt")
    t = read_ngsim(tmp_path / "a@b.txt")
    assert t.recordings == ["a@b"] and len(t.df) > 0


def test_per_vehicle_files_go_back_to_their_own_metres():
    """The per-vehicle rows are in metres (local_x(m), local_y(m), front bumper) and read through the feet
    layouts: their recording's transform takes predictions back to the file's metres, not to feet."""
    from conftest import PARTIAL_DIR, need

    f = sorted(need(PARTIAL_DIR).glob("*.csv"))[0]
    t = read_ngsim(f)
    (rec,) = t.recordings
    tf = t.transforms[rec]
    assert tf.units == "m" and tuple(tf.axes) == ("local_x", "local_y")
    d = t.df.sort_values("frame")
    raw = pd.read_csv(f).sort_values("Frame_ID")
    back = tf.road_to_source(d[["lon", "lat"]].to_numpy(), d["length"].to_numpy())
    np.testing.assert_allclose(back, raw[["local_x(m)", "local_y(m)"]].to_numpy(), atol=1e-6)
