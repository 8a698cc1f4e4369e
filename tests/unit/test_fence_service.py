"""The service's fence without sockets (the Rig of test_service_unit: the simulator's sans-IO
vehicle, fake links, a manual clock): uploads refused on predicted paths, a breach while
driving stops the rover, FENCE_STATUS / SYS_STATUS, persistence."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_service_unit import ACC, Rig, sim_a
from vfo_rt.mavlink.modes import AUTO, HOLD
from vfo_rt.mission.fence import CMD_CIRCLE_EXC, CMD_POLY_INC
from vfo_rt.mission.items import MissionItem, to_mission_item_int

FENCE = mav.MAV_MISSION_TYPE_FENCE
LOCAL = mav.MAV_FRAME_LOCAL_NED
DEN = mav.MAV_RESULT_DENIED
# SimA from (-4, 3.5): its polyline keeps 1.0 <= y <= 3.5, its predicted path reaches y 3.80.
LOOSE = [(-4.5, 0.5), (-4.5, 4.5), (2.0, 4.5), (2.0, 0.5)]
TIGHT = [(-4.5, 0.5), (-4.5, 3.6), (2.0, 3.6), (2.0, 0.5)]


def polygon(pts) -> list[MissionItem]:
    return [MissionItem(seq=i, frame=LOCAL, command=CMD_POLY_INC, param1=len(pts), x=x, y=y,
                        mission_type=FENCE) for i, (x, y) in enumerate(pts)]


def exclusion_on_waypoint_2() -> list[MissionItem]:
    return [*polygon(LOOSE), MissionItem(seq=4, frame=LOCAL, command=CMD_CIRCLE_EXC,
                                         param1=0.3, x=-1.0, y=1.0, mission_type=FENCE)]


def said(r: Rig, since: int = 0, severity: int | None = None) -> list[str]:
    """The STATUSTEXTs since `since`, long ones' chunks joined."""
    out: list[str] = []
    chunks: dict[int, str] = {}
    for m in r.msgs("STATUSTEXT", since):
        if severity is not None and m.severity != severity:
            continue
        if m.id:
            chunks[m.id] = chunks.get(m.id, "") + m.text
            if len(m.text) < 50:
                out.append(chunks.pop(m.id))
        else:
            out.append(m.text)
    return out


def straight() -> list[MissionItem]:
    """Home and one way-point straight ahead of the start pose: a path along the polyline."""
    return [*sim_a()[:1], MissionItem(seq=1, frame=LOCAL, command=16, param2=0.05, x=-2.0, y=3.5,
                                      param4=math.nan)]


def upload_fence(r: Rig, items: list[MissionItem], max_ticks: int = 100):
    mark = len(r.got)
    r.send(mav.MAVLink_mission_count_message(1, 1, len(items), FENCE))
    for _ in range(max_ticks):
        r.tick()
        new, mark = r.got[mark:], len(r.got)
        for m in new:
            if m.get_type() == "MISSION_ACK":
                assert m.mission_type == FENCE
                return m
            if m.get_type() == "MISSION_REQUEST_INT":
                assert m.mission_type == FENCE
                r.send(to_mission_item_int(items[m.seq], 1, 1))
    raise AssertionError("no MISSION_ACK for the fence")


@pytest.fixture
def rig() -> Rig:
    r = Rig()
    r.tick(5)
    return r


def test_a_mission_whose_predicted_path_leaves_the_fence_is_refused(rig: Rig):
    assert rig.upload(straight()).type == mav.MAV_MISSION_ACCEPTED
    assert upload_fence(rig, polygon(TIGHT)).type == mav.MAV_MISSION_ACCEPTED
    before = rig.svc.missions.mission
    mark = len(rig.got)
    ack = rig.upload(sim_a())
    assert ack.type == mav.MAV_MISSION_INVALID
    (text,) = said(rig, mark)
    assert text.startswith("Mission rejected: predicted path leaves inclusion polygon 1 at (")
    assert text.endswith(" m outside")
    outside_m = float(text.rsplit(", ", 1)[1].split()[0])
    assert 0.1 < outside_m < 0.3  # the path reaches y 3.80 against the 3.6 edge
    assert rig.svc.missions.mission == before and rig.svc.route.n_waypoints == 1


def test_a_fence_the_active_mission_breaks_is_refused(rig: Rig):
    assert rig.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert upload_fence(rig, polygon(LOOSE)).type == mav.MAV_MISSION_ACCEPTED
    mark = len(rig.got)
    assert upload_fence(rig, polygon(TIGHT)).type == mav.MAV_MISSION_INVALID
    assert said(rig, mark)[0].startswith(
        "Fence rejected: the mission's predicted path leaves inclusion polygon 1 at (")
    assert [(it.x, it.y) for it in rig.svc.missions.plan(FENCE)] == LOOSE
    assert rig.svc.fence.zones[0].xs_m == (-4.5, -4.5, 2.0, 2.0)


def test_fence_enable_0_checks_nothing(rig: Rig):
    rig.set_param("FENCE_ENABLE", 0)
    assert upload_fence(rig, polygon(TIGHT)).type == mav.MAV_MISSION_ACCEPTED
    assert rig.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    mark = len(rig.got)
    rig.set_param("FENCE_ENABLE", 1)  # said, not undone: a breach will stop it
    assert any(t.startswith("Fence on, but the mission's predicted path leaves")
               for t in said(rig, mark))


def test_a_breach_while_driving_holds_and_auto_is_refused_until_inside(rig: Rig):
    rig.set_param("FENCE_ENABLE", 0)
    assert rig.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert upload_fence(rig, exclusion_on_waypoint_2()).type == mav.MAV_MISSION_ACCEPTED
    rig.set_param("FENCE_ENABLE", 1)
    assert rig.arm() == ACC and rig.set_mode(AUTO) == ACC
    mark = len(rig.got)
    rig.tick_until(lambda: rig.svc.fence_breach is not None, 3000)
    rig.tick(2)
    crit = said(rig, mark, mav.MAV_SEVERITY_CRITICAL)
    assert len(crit) == 1 and crit[0].startswith("Fence breach: inside exclusion circle 1 at (")
    assert crit[0].endswith(" m: HOLD")
    o = rig.svc.fw.odom
    assert math.hypot(o.x_m + 1.0, o.y_m - 1.0) < 0.31  # stopped just inside the circle
    assert rig.svc.mode == HOLD and rig.svc.armed and not rig.svc.driving
    sp = rig.setpoints()[-1]
    assert (sp.yaw_rate, sp.vx) == (0.0, 0.0)
    ack = rig.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO)
    assert ack.result == DEN
    assert "AUTO: fence breached" in said(rig)[-1]
    # FENCE_STATUS and SYS_STATUS tell the stations
    fs = rig.svc.fence_status_msg()
    assert (fs.breach_status, fs.breach_count, fs.breach_type) == (1, 1, mav.FENCE_BREACH_BOUNDARY)
    st = rig.svc.streams.sys_status()
    bit = mav.MAV_SYS_STATUS_GEOFENCE
    assert st.onboard_control_sensors_present & bit and st.onboard_control_sensors_enabled & bit
    assert not st.onboard_control_sensors_health & bit
    # a way out: the fence off; the mission then resumes
    mark = len(rig.got)
    rig.set_param("FENCE_ENABLE", 0)
    rig.tick(6)
    assert "Fence: no breach now" in said(rig, mark)
    assert rig.set_mode(AUTO) == ACC
    rig.tick(20)
    assert rig.svc.driving
    assert rig.svc.fence_status_msg().breach_status == 0


def test_no_fence_no_fence_status_and_the_bit_healthy_as_before(rig: Rig):
    assert rig.svc.fence_status_msg() is None
    st = rig.svc.streams.sys_status()
    bit = mav.MAV_SYS_STATUS_GEOFENCE
    assert not st.onboard_control_sensors_present & bit and st.onboard_control_sensors_health & bit


def test_the_fence_survives_a_new_service_and_a_mission_checked_against_it(tmp_path):
    r = Rig(state_dir=tmp_path)
    r.tick(5)
    assert upload_fence(r, polygon(TIGHT)).type == mav.MAV_MISSION_ACCEPTED
    assert r.upload(straight()).type == mav.MAV_MISSION_ACCEPTED
    r.svc.close()
    r2 = Rig(state_dir=tmp_path, profile=0)
    assert r2.svc.missions.plan(FENCE) == r.svc.missions.plan(FENCE)
    assert r2.svc.fence.zones[0].name == "inclusion polygon 1"
    assert r2.svc.route.n_waypoints == 1
    r2.tick(5)
    assert r2.upload(sim_a()).type == mav.MAV_MISSION_INVALID
    # clearing is persisted too
    r2.send(mav.MAVLink_mission_clear_all_message(1, 1, FENCE))
    r2.tick(2)
    r2.svc.close()
    r3 = Rig(state_dir=tmp_path)
    assert r3.svc.fence.empty and r3.svc.missions.plan(FENCE) == []
    r3.svc.close()


def test_a_global_fence_moves_with_the_firmware_origin(rig: Rig):
    from vfo_rt.core.geo import ned_to_latlon

    lat0, lon0 = rig.svc.fw.origin_latlon
    pts = [ned_to_latlon(n, e, lat0, lon0) for n, e in LOOSE]
    items = [MissionItem(seq=i, frame=mav.MAV_FRAME_GLOBAL, command=CMD_POLY_INC, param1=4,
                         x=la, y=lo, mission_type=FENCE) for i, (la, lo) in enumerate(pts)]
    assert upload_fence(rig, items).type == mav.MAV_MISSION_ACCEPTED
    assert rig.svc.fence.zones[0].xs_m[0] == pytest.approx(-4.5, abs=0.01)  # 1e-7 deg on the wire
    rig.svc.fw._set_origin(*ned_to_latlon(10.0, 0.0, lat0, lon0))  # the EKF origin moved north
    rig.tick()
    assert rig.svc.fence.zones[0].xs_m[0] == pytest.approx(-14.5, abs=0.01)
    assert rig.svc.fence_origin == rig.svc.fw.origin_latlon


def fence_enable(r: Rig, *params: float) -> int:
    return r.command(mav.MAV_CMD_DO_FENCE_ENABLE, *params).result


def test_do_fence_enable_sets_fence_enable_as_a_station_would(rig: Rig):
    """MAV_CMD_DO_FENCE_ENABLE (MAVProxy's `fence enable`/`disable`, a QGC action) answers as
    ArduPilot does: 0 off, 1 on (FAILED while no fence is stored), 2 the floor off (a rover
    has none). The stations are told FENCE_ENABLE's new value; turning it on checks the path."""
    assert fence_enable(rig, 1) == mav.MAV_RESULT_FAILED  # nothing to enable
    assert "Fence enable: no fence stored" in said(rig)
    assert rig.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert fence_enable(rig, 0) == ACC
    assert rig.svc.params.get("FENCE_ENABLE") == 0 and not rig.svc.fence_enabled
    assert upload_fence(rig, polygon(TIGHT)).type == mav.MAV_MISSION_ACCEPTED  # not checked
    mark = len(rig.got)
    assert fence_enable(rig, 1) == ACC
    assert rig.svc.fence_enabled
    told = [m for m in rig.msgs("PARAM_VALUE", mark) if m.param_id == "FENCE_ENABLE"]
    assert [(m.param_value, m.param_count) for m in told] == [(1.0, rig.svc.param_merge.count)]
    assert any(t.startswith("Fence on, but the mission's predicted path leaves")
               for t in said(rig, mark))
    assert fence_enable(rig, 2) == ACC and rig.svc.fence_enabled  # no floor: nothing changes


@pytest.mark.parametrize("params, result", [
    ((1, mav.FENCE_TYPE_POLYGON | mav.FENCE_TYPE_CIRCLE | mav.FENCE_TYPE_ALT_MAX), ACC),
    ((0, mav.FENCE_TYPE_ALT_MAX), ACC),  # altitude fences only: none here, nothing changes
    ((0, mav.FENCE_TYPE_POLYGON), DEN),  # polygons and circles go together
    ((3,), DEN),
    ((math.nan,), DEN),
])
def test_do_fence_enable_params(rig: Rig, params, result):
    assert upload_fence(rig, polygon(LOOSE)).type == mav.MAV_MISSION_ACCEPTED
    assert fence_enable(rig, *params) == result
    assert rig.svc.fence_enabled  # none of these turned it off
