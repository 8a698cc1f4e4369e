import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import RouteError, RouteSettings, build_route

S = RouteSettings(kp=5.0, eta=3.5, u2_mps=0.4, eps_m=0.1)
L = mav.MAV_FRAME_LOCAL_NED


def wp(seq, x, y, **kw):
    return MissionItem(seq, kw.pop("frame", L), mav.MAV_CMD_NAV_WAYPOINT, x=x, y=y, **kw)


def home():
    return wp(0, 0.0, 0.0)


def test_simb_file_maps_reverse_segments():
    r = build_route(read_mission_file(builtin_mission("simB")), S)
    assert [w.sgn for w in r.plan.waypoints] == [1, -1, -1, 1, 1]
    assert [w.seq for w in r.plan.waypoints] == [1, 3, 4, 6, 7]
    assert all(w.eps_m == 0.005 for w in r.plan.waypoints)
    assert r.plan.theta_rad[-1] == pytest.approx(1.57, abs=1e-6)
    assert r.segment_of_seq(2) == 2 and r.segment_of_seq(7) == 5 and r.segment_of_seq(8) is None


def test_home_only_is_an_empty_mission():
    assert build_route([home()], S).plan is None
    assert build_route([], S).plan is None


def test_defaults_speed_and_final_yaw_nan():
    items = [home(), wp(1, 1.0, 0.0),
             MissionItem(2, 2, mav.MAV_CMD_DO_CHANGE_SPEED, param1=1, param2=0.8),
             wp(2 + 1, 1.0, 1.0, param4=math.nan)]
    r = build_route(items, S)
    w = r.plan.waypoints
    assert w[0].eps_m == 0.1 and w[0].u2_mps == 0.4 and w[1].u2_mps == 0.8
    assert r.plan.theta_rad[-1] == pytest.approx(math.pi / 2) and not r.final_yaw_given


def test_global_frame_about_home():
    lat0, lon0 = 52.4, 16.95
    lat, lon = ned_to_latlon(10.0, -5.0, lat0, lon0)
    items = [MissionItem(0, mav.MAV_FRAME_GLOBAL, 16, x=lat0, y=lon0),
             wp(1, lat, lon, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT)]
    w = build_route(items, S).plan.waypoints[0]
    assert w.x_m == pytest.approx(10.0, abs=1e-6) and w.y_m == pytest.approx(-5.0, abs=1e-6)


@pytest.mark.parametrize(
    "bad, result",
    [
        (wp(1, math.nan, 0.0), mav.MAV_MISSION_INVALID_PARAM5_X),
        (wp(1, 0.0, math.inf), mav.MAV_MISSION_INVALID_PARAM6_Y),
        (wp(1, 1.0, 0.0, frame=mav.MAV_FRAME_BODY_NED), mav.MAV_MISSION_UNSUPPORTED_FRAME),
        (MissionItem(1, 3, mav.MAV_CMD_NAV_LOITER_UNLIM), mav.MAV_MISSION_UNSUPPORTED),
        (MissionItem(1, 2, mav.MAV_CMD_DO_SET_REVERSE, param1=2), mav.MAV_MISSION_INVALID_PARAM1),
        (MissionItem(1, 2, mav.MAV_CMD_DO_CHANGE_SPEED, param2=-3), mav.MAV_MISSION_INVALID_PARAM2),
        (wp(1, 1.0, 0.0, param2=-1.0), mav.MAV_MISSION_INVALID_PARAM2),
        (wp(1, 1.0, 0.0, frame=mav.MAV_FRAME_GLOBAL), mav.MAV_MISSION_ERROR),  # no origin
    ],
)
def test_refusals_carry_the_mission_result(bad, result):
    with pytest.raises(RouteError) as ei:
        build_route([home(), bad, wp(2, 5.0, 5.0)], S)
    assert ei.value.result == result and ei.value.seq == 1


def test_coincident_waypoints_refused_with_the_item():
    with pytest.raises(RouteError) as ei:
        build_route([home(), wp(1, 1.0, 1.0), wp(2, 1.0, 1.0)], S)
    assert ei.value.result == mav.MAV_MISSION_INVALID and ei.value.seq == 2
    assert "coincides" in str(ei.value)


def test_bad_sequence_refused():
    with pytest.raises(RouteError) as ei:
        build_route([home(), wp(2, 1.0, 1.0)], S)
    assert ei.value.result == mav.MAV_MISSION_INVALID_SEQUENCE


@pytest.mark.parametrize("lat, lon", [(-152.6, 16.9), (90.0, 0.0), (52.4, 181.0)])
def test_a_global_home_row_that_is_no_place_is_refused_as_item_0(lat, lon):
    items = [MissionItem(0, mav.MAV_FRAME_GLOBAL, 16, x=lat, y=lon),
             wp(1, 52.4, 16.95, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT),
             wp(2, 52.40001, 16.95, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT)]
    with pytest.raises(RouteError) as ei:
        build_route(items, S)
    assert ei.value.seq == 0 and ei.value.result == mav.MAV_MISSION_INVALID_PARAM5_X
    assert "home" in str(ei.value)
