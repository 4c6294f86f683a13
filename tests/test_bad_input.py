"""Every class of bad input the reliability issue lists, each with a tiny file: a DataError / ConfigError
naming the file, line or element and the field, or (where the input is valid but odd) data that is right."""
from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from conftest import COMMONROAD_DIR, need, synthetic_tracks, weaving_tracks
from gstcn.cli import main
from gstcn.data.commonroad import read_commonroad
from gstcn.data.ngsim import read_ngsim, write_ngsim
from gstcn.data.prepare import prepare
from gstcn.data.scenes import SceneConfig, SceneDataset, SplitConfig
from gstcn.errors import ConfigError, DataError


def _csv(tmp_path, name="t.csv", seconds=10.0):
    p = tmp_path / name
    write_ngsim(weaving_tracks(seconds=seconds, per_lane=2), p, layout="csv", location="us-101")
    return p, pd.read_csv(p, dtype=str, keep_default_na=False)


def _write(df, p):
    df.to_csv(p, index=False)
    return p


@pytest.mark.parametrize("column,value,expect", [
    ("Lane_ID", "40000", r"line 5: field Lane_ID = 40000.* outside 0\.\.1000"),  # was stored as -25536 (int16)
    ("Lane_ID", "-2", r"line 5: field Lane_ID = -2.* outside"),
    ("v_length", "1e308", r"line 5: field v_Length = .* outside"),
    ("v_length", "0", r"line 5: field v_Length = 0.* outside"),
    ("v_length", "-4", r"line 5: field v_Length = -4.* outside"),
    ("v_length", "nan", r"line 5: field v_Length is empty or NaN"),
    ("Local_Y", "1e300", r"line 5: field Local_Y = .* outside"),
    ("Local_X", "inf", r"line 5: field Local_X is not finite"),
    ("Vehicle_ID", "7.5", r"line 5: field Vehicle_ID = 7\.5 is not a whole number"),
    ("Frame_ID", "12.25", r"line 5: field Frame_ID = 12\.25 is not a whole number"),
    ("Frame_ID", "1000000000", r"line 5: field Frame_ID = 1000000000 is more than 864000 frames"),
    ("Location", "", r"line 5: field Location is empty"),
])
def test_out_of_range_and_malformed_fields_are_named(tmp_path, column, value, expect):
    p, df = _csv(tmp_path)
    df.loc[3, column] = value
    with pytest.raises(DataError, match=expect) as e:
        read_ngsim(_write(df, tmp_path / "bad.csv"))
    assert "bad.csv" in str(e.value)


def test_line_numbers_count_the_blank_lines_and_a_non_utf8_byte_names_its_line(tmp_path):
    p, df = _csv(tmp_path)
    lines = p.read_text().splitlines()
    lines[6] = lines[6].replace(",", ",x", 1)  # Frame_ID of file line 7 becomes text
    lines.insert(2, "   ")
    (tmp_path / "blank.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"blank\.csv: line 8: field Frame_ID is not a number"):
        read_ngsim(tmp_path / "blank.csv")
    raw = p.read_bytes().split(b"\n")
    raw[4] = raw[4].replace(b",", b",\xff", 1)
    (tmp_path / "latin.csv").write_bytes(b"\n".join(raw))
    with pytest.raises(DataError, match=r"latin\.csv: line 5: field Frame_ID is not a number"):
        read_ngsim(tmp_path / "latin.csv")


def test_a_ragged_line_after_blank_lines_is_named_by_its_line_in_the_file(tmp_path):
    p, _ = _csv(tmp_path)
    lines = p.read_text().splitlines()
    lines[9] += ",1,2"  # file line 10 before the blank lines go in
    lines[2:2] = ["", "  "]  # now file line 12
    (tmp_path / "r.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"r\.csv: malformed line: .*line 12, saw 27"):
        read_ngsim(tmp_path / "r.csv")
    (tmp_path / "mac.csv").write_bytes(p.read_bytes().replace(b"\n", b"\r"))  # classic Mac line ends
    pd.testing.assert_frame_equal(read_ngsim(tmp_path / "mac.csv").df, read_ngsim(p).df)


def test_missing_last_field_header_only_and_location_filter_with_empty_locations(tmp_path):
    p, df = _csv(tmp_path)
    lines = p.read_text().splitlines()
    short = lines[:]
    short[4] = short[4].rsplit(",", 1)[0]  # the row lacks its Location
    (tmp_path / "short.csv").write_text("\n".join(short) + "\n")
    with pytest.raises(DataError, match=r"short\.csv: line 5: field Location is empty"):
        read_ngsim(tmp_path / "short.csv")
    with pytest.raises(DataError, match=r"short\.csv: line 5: field Location is empty"):
        read_ngsim(tmp_path / "short.csv", location="us-101")
    (tmp_path / "header.csv").write_text(lines[0] + "\n")
    with pytest.raises(DataError, match=r"header\.csv: no data rows"):
        read_ngsim(tmp_path / "header.csv")


def test_a_teleport_is_not_kept_as_motion(tmp_path):
    """A vehicle that jumps 1,000 ft (an id handed on, a tracking swap) becomes two tracks: no window holds the
    1,544 m/s step, and the rest of the data is the same."""
    df = synthetic_tracks(n_lanes=2, per_lane=2, seconds=30.0)
    write_ngsim(df, tmp_path / "clean.txt")
    jump = df.copy()
    sel = (jump["vehicle_id"] == 1) & (jump["frame"] >= 150)
    jump.loc[sel, "lon"] += 1000 * 0.3048
    write_ngsim(jump, tmp_path / "jump.txt")
    for clean in (True, False):
        ds = prepare([tmp_path / "jump.txt"], clean=clean)
        ref = prepare([tmp_path / "clean.txt"], clean=clean)
        g = ds.gather(np.arange(len(ds)))
        xy = np.concatenate([g["hist"], g["fut"]], axis=2)
        step = np.linalg.norm(np.diff(xy, axis=2), axis=-1) * 5.0
        assert np.nanmax(step) < 50.0
        assert (ds.trk_vid == 1).sum() >= 2 and (ref.trk_vid == 1).sum() == 1
        assert len(ds) < len(ref)  # windows across the jump are gone, the others stay
        assert len(ds) >= len(ref) - 2 * 8 * len(np.unique(ref.trk_vid))


def test_per_vehicle_rows_far_to_the_side_are_refused(tmp_path):
    """The per-vehicle layout has no lane column: lanes follow from local_x, so local_x 500 m would become
    lane 142; it is an error naming the line instead."""
    src = need(COMMONROAD_DIR.parent / "ngsim-us101-partial") / "1002.csv"
    df = pd.read_csv(src)
    df.loc[5, "local_x(m)"] += 500.0
    df.to_csv(tmp_path / "far.csv", index=False)
    with pytest.raises(DataError, match=r"far\.csv: line 7: field local_x\(m\) = .* puts the vehicle in lane 1\d\d"):
        read_ngsim(tmp_path / "far.csv")


def test_no_sample_on_the_5hz_grid_is_an_error(tmp_path):
    df = synthetic_tracks(n_lanes=1, per_lane=2, seconds=10.0)
    df = df[df["frame"] % 2 == 1]
    write_ngsim(df, tmp_path / "odd.txt")
    with pytest.raises(DataError, match=r"odd\.txt.*no samples at 5 Hz"):
        prepare([tmp_path / "odd.txt"])


def test_valid_variants_are_read_as_the_plain_file(tmp_path):
    p, _ = _csv(tmp_path)
    ref = read_ngsim(p).df
    (tmp_path / "t2.csv.gz").write_bytes(gzip.compress(b"\xef\xbb\xbf" + p.read_bytes().replace(b"\n", b"\r\n")))
    pd.testing.assert_frame_equal(read_ngsim(tmp_path / "t2.csv.gz").df, ref)


@pytest.mark.parametrize("args,expect", [
    (["--history", "-3"], r"--history \(hist_seconds\) must be a number"),
    (["--future", "0"], r"--future \(fut_seconds\) must be a number"),
    (["--range", "-5"], r"--range \(lon_range\) must be a number"),
    (["--block", "0"], r"--block \(block_seconds\) must be a number"),
    (["--stride", "nan"], r"--stride \(stride_seconds\)"),
    (["--history", "0.1"], r"give 1 history and 25 future points"),
    (["--fractions", "1", "-1", "0"], r"--fractions must be three non-negative"),
    (["--max-gap", "-1"], r"--max-gap \(max_gap\) must be a non-negative"),
    (["--adjacent-lanes", "-1"], r"--adjacent-lanes must be a whole number"),
])
def test_prepare_options_out_of_range_are_refused_by_name(tmp_path, capsys, args, expect):
    p, _ = _csv(tmp_path)
    assert main(["prepare", str(p), "--out", str(tmp_path / "x.npz"), *args]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert pytest.importorskip("re").search(expect, err), err
    assert not (tmp_path / "x.npz").exists()


def test_config_errors_are_config_errors():
    with pytest.raises(ConfigError):
        SceneConfig(hz=3.0)
    with pytest.raises(ConfigError):
        SplitConfig(method="sideways")


def test_a_damaged_cache_is_named_not_a_key_error(tmp_path):
    p, _ = _csv(tmp_path, seconds=12.0)
    ds = prepare([p], out=tmp_path / "ok.npz")
    z = dict(np.load(tmp_path / "ok.npz"))
    cases = {"missing.npz": {k: v for k, v in z.items() if k != "members"},
             "members.npz": {**z, "members": z["members"] + 10_000},
             "centre.npz": {**z, "sc_centre": z["sc_n"] + 1},
             "pos.npz": {**z, "pos": np.where(z["valid"][:, None], np.inf, z["pos"])},
             "short.npz": {**z, "valid": z["valid"][:-3]},
             "meta.npz": {**z, "meta": np.frombuffer(b'{"format": "gstcn-scenes-1"}', np.uint8)}}
    expect = {"missing.npz": "lacks the array", "members.npz": "track index", "centre.npz": "sc_centre",
              "pos.npz": "not finite", "short.npz": "disagree", "meta.npz": "meta"}
    for name, arrays in cases.items():
        np.savez(tmp_path / name, **arrays)
        with pytest.raises(DataError, match=expect[name]) as e:
            SceneDataset.load(tmp_path / name)
        assert name in str(e.value)
    assert len(SceneDataset.load(tmp_path / "ok.npz")) == len(ds)


# ----------------------------------------------------------------------------------------------- CommonRoad
def _xml(tmp_path, edit, name="bad.xml"):
    src = need(COMMONROAD_DIR) / "USA_US101-1_1_T-1.xml"
    root = ET.parse(src).getroot()
    edit(root)
    p = tmp_path / name
    p.write_bytes(ET.tostring(root))
    return p


def _first_state(root):
    obs = next(e for e in root if e.tag == "dynamicObstacle")
    return obs, next(obs.iter("state"))


def _set(el, tag, value):
    for e in el.iter(tag):
        for x in e.iter("exact"):
            x.text = value


def _first_position_x(r):
    return _first_state(r)[1].find("position").find("point").find("x")


def _remove_position(r):
    state = _first_state(r)[1]
    state.remove(state.find("position"))


def _lanelet_x(r):
    return next(r.iter("lanelet")).find("leftBound").find("point").find("x")


def _first_length(r):
    return next(x for x in r if x.tag == "dynamicObstacle").find("shape").find("rectangle").find("length")


ORIENTATION = r"dynamicObstacle \d+ / .*orientation / exact = '1e20' is not a sane angle"
TIME = r"time / exact = '100000000000': a time step is a whole number"


@pytest.mark.parametrize("edit,expect", [
    (lambda r: _set(_first_state(r)[1], "orientation", "1e20"), ORIENTATION),  # commonroad-io would loop
    (lambda r: setattr(_first_position_x(r), "text", "nan"), r"dynamicObstacle \d+ / .* x = 'nan' is not finite"),
    (lambda r: setattr(_first_position_x(r), "text", "abc"), r"position / point / x = 'abc' is not a number"),
    (lambda r: setattr(_first_position_x(r), "text", "1e300"), r"is not a finite coordinate within"),
    (_remove_position, r"not a readable|no point position"),
    (lambda r: _set(_first_state(r)[1], "time", "100000000000"), TIME),
    (lambda r: setattr(_lanelet_x(r), "text", "nan"), r"lanelet \d+ / leftBound / point / x = 'nan' is not finite"),
    (lambda r: setattr(_first_length(r), "text", "0"), r"shape length 0 m|not a readable"),
])
def test_commonroad_bad_values_are_named(tmp_path, edit, expect):
    p = _xml(tmp_path, edit)
    with pytest.raises(DataError, match=expect) as e:
        read_commonroad(p)
    assert "bad.xml" in str(e.value)


def test_evaluate_tells_two_checkpoints_of_one_run_apart_and_refuses_one_given_twice(tiny_data, tiny_checkpoint,
                                                                                      tmp_path, capsys):
    """best.ckpt and last.ckpt of one run are two rows named by their files (they once shared a label, the
    second replacing the first); the same file twice is refused by name."""
    import json
    from pathlib import Path

    from gstcn.cli import main

    _, npz, _ = tiny_data
    ckdir = Path(tiny_checkpoint).parent
    both = [ckdir / "best.ckpt", ckdir / "last.ckpt"]
    assert all(p.exists() for p in both)
    run = ckdir.parent.name
    assert main(["evaluate", "--checkpoint", *map(str, both), "--data", str(npz), "--samples", "0", "--no-cv",
                 "--out", str(tmp_path / "r")]) == 0
    assert set(json.loads((tmp_path / "r.json").read_text())["results"]) == {f"GSTCN ({run}, best)",
                                                                              f"GSTCN ({run}, last)"}
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(both[0]), str(both[0]), "--data", str(npz), "--samples", "0",
                 "--no-cv"]) != 0
    assert "is given twice" in capsys.readouterr().err
    # files beside their runs' folders (a calibrated checkpoint: <run>/calibrated.ckpt) of two runs: two rows
    import shutil

    outside = []
    for r in ("run-a", "run-b"):
        (tmp_path / r).mkdir()
        outside.append(tmp_path / r / "calibrated.ckpt")
        shutil.copy(both[0], outside[-1])
    assert main(["evaluate", "--checkpoint", *map(str, outside), "--data", str(npz), "--samples", "0", "--no-cv",
                 "--out", str(tmp_path / "o")]) == 0
    assert set(json.loads((tmp_path / "o.json").read_text())["results"]) == {"GSTCN (run-a, calibrated)",
                                                                              "GSTCN (run-b, calibrated)"}


class _NotWeights:  # an object a weights-only load refuses
    pass


def test_a_file_that_is_not_a_checkpoint_is_named_without_torchs_advice_to_run_it(tmp_path):
    """A text file, and a pickle holding objects: refused naming the file, and not with torch's advice to load it
    with weights_only=False (which would run the code the file names)."""
    import torch

    from gstcn.models.checkpoint import read_checkpoint

    (tmp_path / "a.txt").write_text("hello\n")
    torch.save({"a": _NotWeights()}, tmp_path / "obj.ckpt")
    (tmp_path / "config.json").write_text('{"model": {}}')
    for f, said in (("a.txt", "KeyError"), ("obj.ckpt", "not a pickle of tensors"),
                    ("config.json", "not a pickle of tensors")):
        with pytest.raises(ValueError, match=f"{f}: not a readable checkpoint") as e:
            read_checkpoint(tmp_path / f)
        assert said in str(e.value) and "weights_only" not in str(e.value)
