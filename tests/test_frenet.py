"""The lane-aligned (Frenet) road frame: exact round trips on real curved and straight roads, lanes that
keep their lat along the road, covariances through the local Jacobian, persistence."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import COMMONROAD_DIR, SHARED_DATA, need
from gstcn.data.commonroad import read_commonroad
from gstcn.data.frenet import FrenetTransform
from gstcn.data.tracks import SourceTransform, transform_from_dict

MONA_FILE = SHARED_DATA / "mona-munich-commonroad" / "east" / "C-DEU_MONAEast-2_1_T-79.xml"
US101_FILE = COMMONROAD_DIR / "USA_US101-13_1_T-1.xml"


@pytest.mark.parametrize("path", [MONA_FILE, US101_FILE], ids=["mona-east", "us101"])
def test_round_trip_to_the_source_coordinates_on_real_files(path):
    t = read_commonroad(need(path), road_frame="frenet")
    for rec, tf in t.transforms.items():
        assert isinstance(tf, FrenetTransform)
        road = t.df[t.df["recording"] == rec][["lon", "lat"]].to_numpy()
        src = tf.road_to_source(road)
        np.testing.assert_allclose(tf.source_to_road(src), road, atol=1e-6)
        # and from the source side: every lanelet vertex of the file
        np.testing.assert_allclose(tf.road_to_source(tf.source_to_road(src)), src, atol=1e-6)


def _lat_range_of_lane_keepers(tracks) -> float:
    df = tracks.df
    g = df.groupby(["recording", "vehicle_id"])
    keep = (g["lane"].transform("nunique") == 1) & (g["lon"].transform(lambda x: x.max() - x.min()) > 80)
    d = df[keep & (df["lane"] > 0)]
    return float(d.groupby(["recording", "vehicle_id"])["lat"].agg(lambda x: x.max() - x.min()).median())


def test_vehicles_that_keep_their_lane_keep_their_lat_on_a_curved_road():
    """MONA-East bends: in the rigid frame a vehicle that stays in its lane drifts about 9 m in lat over
    its track (in this file); along the lanes about 2 m (lane changes excluded)."""
    rigid, frenet = read_commonroad(need(MONA_FILE), road_frame="rigid"), read_commonroad(MONA_FILE, "frenet")
    r, f = _lat_range_of_lane_keepers(rigid), _lat_range_of_lane_keepers(frenet)
    assert r > 5.0 and f < r / 3, (r, f)
    lanes = frenet.df[frenet.df["lane"].between(1, 3)].groupby(["recording", "lane"])["lat"].median()
    for rec in frenet.recordings:  # lane 1 is leftmost: lat grows to the right, one lane width apart
        lat = lanes[rec].to_numpy()
        assert (np.diff(lat) > 2.0).all() and lat[0] < 3.0, lanes[rec]


def test_a_straight_reference_is_a_rotation_and_covariances_follow_the_jacobian():
    knots = np.stack([np.linspace(0, 100, 21) * 0.6, -np.linspace(0, 100, 21) * 0.8], -1)  # straight, rotated
    f = FrenetTransform(knots)
    rigid = SourceTransform(np.array([[0.6, -0.8], [-0.8, -0.6]]), np.zeros(2))
    pts = np.array([[10.0, -30.0], [50.0, -20.0], [-5.0, 2.0], [90.0, -140.0]])  # incl. beyond the ends
    np.testing.assert_allclose(f.source_to_road(pts), rigid.source_to_road(pts), atol=1e-9)
    cov = np.array([[4.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(f.cov_to_source(cov, road=f.source_to_road(pts[:1]))[0], rigid.cov_to_source(cov),
                               atol=1e-6)
    # on a circle of radius 200 m, at lat = 0 the Jacobian is a rotation: the variances' sum is kept
    a = np.linspace(0, 1.0, 41)
    arc = FrenetTransform(np.stack([200 * np.sin(a), 200 * np.cos(a)], -1))
    c = arc.cov_to_source(cov, road=np.array([100.0, 0.0]))
    assert np.trace(c) == pytest.approx(np.trace(cov), rel=1e-4)  # lon = knot chords, 3e-5 shorter than the arc
    with pytest.raises(ValueError, match="give road="):
        arc.cov_to_source(cov)


def test_the_frame_is_stored_and_read_back(tmp_path):
    t = read_commonroad(need(US101_FILE), road_frame="frenet")
    tf = next(iter(t.transforms.values()))
    back = transform_from_dict(tf.to_dict())
    assert isinstance(back, FrenetTransform) and back.same_as(tf)
    pts = np.array([[0.0, 0.0], [50.0, -40.0]])
    np.testing.assert_allclose(back.source_to_road(pts), tf.source_to_road(pts), atol=1e-12)
    assert isinstance(transform_from_dict(SourceTransform(np.eye(2), np.zeros(2)).to_dict()), SourceTransform)


def test_missing_points_stay_missing_through_the_frame():
    from gstcn.data.frame import to_model_frame

    f = FrenetTransform(np.stack([np.linspace(0, 100, 21), np.zeros(21)], -1))
    h = np.stack([np.linspace(-30, 0, 16), np.full(16, -2.0)], -1)[None, None].repeat(2, 1)
    h[0, 1, :3] = np.nan  # the second vehicle appears 0.6 s into the history
    mask = np.isfinite(h).all(-1)
    rel, origin = to_model_frame(h, mask, np.array([0]), f)
    assert np.isfinite(rel).all() and np.isfinite(origin).all()
    np.testing.assert_allclose(rel[0, 1, :4], np.broadcast_to(rel[0, 1, 3], (4, 2)))  # back-filled
    assert np.isnan(f.source_to_road(np.array([[np.nan, 1.0], [5.0, -2.0]]))[0]).all()


def _lanelet(lid: int, x: np.ndarray, centre_y: np.ndarray):
    from commonroad.scenario.lanelet import Lanelet

    c = np.stack([x, centre_y], -1)
    return Lanelet(c + [0.0, 1.75], c, c - [0.0, 1.75], lid)  # 3.5 m wide, travel along +x, left = +y


def test_the_frame_follows_the_lane_the_others_run_parallel_to_not_the_longest():
    """Three mainline lanes that shift 4 m sideways over 100 m and a straight auxiliary lane beside them
    that starts 2 m earlier (the longest, as on USA_US101-13 and -15): along the longest lane a
    mainline driver would show 4 m of lateral motion; along the lane the others run parallel to
    (``--road-frame frenet-parallel``) none, and only the auxiliary lane's bounds run against the frame."""
    from gstcn.data.frenet import densify, lane_frame, longest_lane, misalignment, parallel_lane

    x = np.linspace(0.0, 200.0, 201)
    shift = 2.0 * (1 + np.tanh((x - 100.0) / 25.0))  # 0 -> 4 m, most of it between x = 50 and 150
    main = [_lanelet(k + 1, x, -1.75 - 3.5 * k + shift) for k in range(3)]
    aux = _lanelet(9, np.linspace(-2.0, 200.0, 203), np.full(203, -1.75 - 3.5 * 3 - 1.0))
    lanelets = main + [aux]
    assert longest_lane(lanelets)[0, 0] == pytest.approx(-2.0)  # the auxiliary lane is the longest
    assert any(np.allclose(parallel_lane(lanelets), m.center_vertices) for m in main)
    frames = {ref: lane_frame(lanelets, [main[0].left_vertices], ref) for ref in ("longest", "parallel")}
    for ref, tf in frames.items():
        lat = [np.ptp(tf.source_to_road(densify(m.left_vertices, 1.0))[:, 1]) for m in main]
        if ref == "longest":
            assert min(lat) > 3.5, lat  # the mainline bounds move 4 m across this frame
        else:
            assert max(lat) < 0.05, lat
            assert tf.source_to_road(main[0].left_vertices)[:, 1].min() == pytest.approx(0.0, abs=1e-3)
    assert misalignment(frames["parallel"], lanelets) < misalignment(frames["longest"], lanelets) / 2


def test_the_parallel_lane_frame_takes_the_lane_keepers_lateral_motion_out_on_us101():
    """USA_US101-13: the longest lane is the auxiliary one, which the mainline lanes bend against by ~2.5 m
    over the first 100 m: a vehicle that keeps its lane moves 3.4 m sideways between lon 0-40 and 100-140 m in
    that frame (median over the 6 such vehicles), 0.8 m along the lane the others run parallel to."""
    moves = {}
    for frame in ("frenet", "frenet-parallel"):
        df = read_commonroad(need(US101_FILE), road_frame=frame).df
        d = df[(df.groupby("vehicle_id")["lane"].transform("nunique") == 1) & (df["lane"] > 0)]
        early = d[d["lon"].between(0, 40)].groupby("vehicle_id")["lat"].median()
        late = d[d["lon"].between(100, 140)].groupby("vehicle_id")["lat"].median()
        both = early.index.intersection(late.index)
        assert len(both) >= 5
        moves[frame] = float(np.median(np.abs(late[both] - early[both])))
    assert moves["frenet"] > 2.5 and moves["frenet-parallel"] < 0.4 * moves["frenet"], moves


def test_a_link_that_turns_back_does_not_join_the_two_carriageways():
    """A two-way road: two lanes along +x, two drawn along -x above them. A successor link between the
    carriageways, drawn straight from one to the other (a map error) or through a connector lanelet that
    turns back (a U-turn), must not make them one direction of travel: the vehicles of the other
    carriageway would become neighbours, driving backwards in the road frame."""
    from commonroad.scenario.lanelet import Lanelet, LaneletNetwork

    from gstcn.data.commonroad import _directions

    x = np.linspace(0.0, 200.0, 101)

    def lane(lid, y, back=False, **links):
        c = np.stack([x[::-1] if back else x, np.full(len(x), y)], -1)
        side = np.array([0.0, -1.75 if back else 1.75])
        return Lanelet(c + side, c, c - side, lid, **links)

    def network(*extra, links1=(), links3=()):
        lls = [lane(1, -1.75, successor=list(links1), adjacent_left=2, adjacent_left_same_direction=True),
               lane(2, 1.75 - 3.5, adjacent_right=1, adjacent_right_same_direction=True),
               lane(3, 5.25, back=True, predecessor=list(links3), adjacent_left=4, adjacent_left_same_direction=True),
               lane(4, 8.75, back=True, adjacent_right=3, adjacent_right_same_direction=True), *extra]
        return LaneletNetwork.create_from_lanelet_list(lls)

    assert _directions(network()) == {1: 0, 2: 0, 3: 1, 4: 1}
    assert _directions(network(links1=[3], links3=[1])) == {1: 0, 2: 0, 3: 1, 4: 1}  # straight across
    a = np.linspace(-np.pi / 2, np.pi / 2, 40)  # a half circle from lane 1's end to lane 3's start
    c = np.stack([200.0 + 3.5 * np.cos(a), 1.75 + 3.5 * np.sin(a)], -1)
    normal = np.stack([np.cos(a), np.sin(a)], -1)
    uturn = Lanelet(c - 1.75 * normal, c, c + 1.75 * normal, 5, predecessor=[1], successor=[3])
    d = _directions(network(uturn, links1=[5], links3=[5]))
    assert {k: d[k] for k in (1, 2, 3, 4)} == {1: 0, 2: 0, 3: 1, 4: 1}
