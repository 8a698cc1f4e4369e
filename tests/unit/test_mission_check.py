"""`check_mission`, the one validation all mission tools share, on local and global rows."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mission.files import format_plan, mission_cruise_speed
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import (
    MAX_DIST_DEFAULT_M,
    RouteError,
    RouteSettings,
    build_route,
    check_mission,
)

LOCAL = mav.MAV_FRAME_LOCAL_NED
WP = mav.MAV_CMD_NAV_WAYPOINT


def _local(*xy: tuple[float, float]) -> list[MissionItem]:
    return [MissionItem(0, LOCAL, WP)] + [
        MissionItem(k, LOCAL, WP, x=x, y=y) for k, (x, y) in enumerate(xy, start=1)]


def test_the_limit_is_the_parameter_default_and_counts_from_home() -> None:
    assert ParamStore().get("VFO_MAX_DIST") == MAX_DIST_DEFAULT_M == RouteSettings().max_dist_m
    check_mission(_local((3000.0, 4000.0)))  # exactly 5 km: allowed
    with pytest.raises(RouteError) as e:
        check_mission(_local((1.0, 0.0), (3000.0, 4000.5)))
    assert e.value.seq == 2 and e.value.result == mav.MAV_MISSION_INVALID_PARAM5_X
    assert e.value.refusal == ("Mission rejected: item 2: way-point just over 5.0 km from home, "
                               "over the 5.0 km limit (VFO_MAX_DIST)")
    with pytest.raises(RouteError, match=r"item 1: way-point 7.5 km from home, over the 5.0 km"):
        check_mission(_local((7500.0, 0.0)))
    with pytest.raises(RouteError, match=r"item 1: way-point 21 m from home, over the 20 m limit"):
        check_mission(_local((21.0, 0.0)), RouteSettings(max_dist_m=20.0))


def test_build_route_runs_the_same_check() -> None:
    with pytest.raises(RouteError, match="over the 5.0 km limit"):
        build_route(_local((1.0, 0.0), (6000.0, 0.0)), RouteSettings())


@pytest.mark.parametrize(("field", "word"), [("x", "x"), ("y", "y")])
def test_non_finite_local_coordinates_are_named(field: str, word: str) -> None:
    rows = _local((1.0, 0.0), (2.0, 0.0))
    rows[2] = MissionItem(2, LOCAL, WP, **{"x": 2.0, "y": 0.0, field: math.inf})
    with pytest.raises(RouteError, match=rf"^item 2: {word} inf is not a finite number$"):
        check_mission(rows)


def test_non_finite_home_is_refused() -> None:
    rows = _local((1.0, 0.0))
    rows[0] = MissionItem(0, mav.MAV_FRAME_GLOBAL, WP, x=math.nan, y=149.0)
    with pytest.raises(RouteError, match=r"^item 0: home \(nan, 149\) is not a finite position$"):
        check_mission(rows)


def test_plan_cruise_speed_is_the_missions() -> None:
    rows = _local((1.0, 0.0))
    assert mission_cruise_speed(rows) == RouteSettings().u2_mps
    assert mission_cruise_speed(rows, 0.8) == 0.8
    rows.insert(1, MissionItem(1, LOCAL, mav.MAV_CMD_DO_CHANGE_SPEED, param2=1.5))
    assert mission_cruise_speed(rows, 0.8) == 1.5
    assert '"cruiseSpeed": 1.5' in format_plan(rows)
