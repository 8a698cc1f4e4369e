"""MAVSDK (its C++ core, through the mavsdk Python package >= 4.1) as the ground station: it must
see an ArduPilot rover, read and write parameters, upload / download a mission with MissionRaw,
arm, start the mission and follow it to the end, and get a refusal that keeps the old mission.

Real processes on loopback: vfo-sim at 10x real time, `vfo-rt run`, MAVSDK listening on UDP.
Skipped where the mavsdk package is not installed (the `gcs` extra installs it on Linux).
"""

from __future__ import annotations

import math
import time

import pytest

mavsdk = pytest.importorskip("mavsdk", minversion="4.1")

from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action.action import Action  # noqa: E402
from mavsdk.plugins.mission_raw.mission_raw import (  # noqa: E402
    MissionItem,
    MissionRaw,
    MissionRawError,
)
from mavsdk.plugins.param.param import Param  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import FlightMode, Telemetry  # noqa: E402

from vfo_rt.core.geo import latlon_to_ned, ned_to_latlon  # noqa: E402
from vfo_rt.mission.files import builtin_mission, read_mission_file  # noqa: E402
from vfo_rt.testing import Harness, free_port, start_sim  # noqa: E402

GLOBAL_RELATIVE_ALT = 3  # MAV_FRAME_GLOBAL_RELATIVE_ALT: x, y = lat, lon * 1e7 in MISSION_ITEM_INT


def _wait(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _raw_items(home_lat: float, home_lon: float, points=None) -> list[MissionItem]:
    """SimA as MAVSDK raw items in the global frame around the vehicle's home, row 0 home."""
    items = read_mission_file(builtin_mission("simA"))
    out = []
    for i, it in enumerate(items):
        x, y = points[i] if points else (it.x, it.y)
        lat, lon = ned_to_latlon(x, y, home_lat, home_lon)
        out.append(MissionItem(i, GLOBAL_RELATIVE_ALT, it.command, int(i == 0), 1, it.param1,
                               it.param2, it.param3, it.param4, round(lat * 1e7),
                               round(lon * 1e7), 0.0, 0))
    return out


@pytest.fixture
def rig():
    procs = Harness()
    m = None
    try:
        _sim, port = start_sim(procs, "--speedup=10", "--start=-1.5708,-4,3.5")
        gport = free_port()
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}",
                     "--gcs", f"udpout:127.0.0.1:{gport}", "--clock", "vehicle", "--no-state"])
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        assert m.add_any_connection(f"udpin://127.0.0.1:{gport}").value == 0
        system = m.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield system
    finally:
        if m is not None:
            m.destroy()
        procs.close()


def test_mavsdk_sees_a_rover_and_flies_sima_with_mission_raw(rig):
    system = rig
    assert system.autopilot_type() == Autopilot.ARDUPILOT
    tel, par, act, raw = Telemetry(system), Param(system), Action(system), MissionRaw(system)

    # parameters: the service's own, typed as the ArduPilot convention has them
    assert par.get_param_float("VFO_KP") == pytest.approx(5.0)
    par.set_param_int("VFO_PROFILE", 0)  # the paper's profile, as Table 3 was computed
    assert par.get_param_int("VFO_PROFILE") == 0
    every = par.get_all_params()
    names = {p.name for p in every.float_params} | {p.name for p in every.int_params}
    assert {"VFO_KP", "VFO_PROFILE", "SYSID_THISMAV"} <= names

    home = _wait(lambda: (h := tel.home()) and math.isfinite(h.latitude_deg) and h, 10.0,
                 "HOME_POSITION")
    items = _raw_items(home.latitude_deg, home.longitude_deg)
    raw.upload_mission(items)
    back = raw.download_mission()
    assert [(i.seq, i.command, i.x, i.y) for i in back] == [
        (i.seq, i.command, i.x, i.y) for i in items]
    assert back[-1].param4 == pytest.approx(items[-1].param4)

    act.arm()
    _wait(tel.armed, 5.0, "armed in the heartbeat")
    raw.start_mission()
    _wait(lambda: tel.flight_mode() == FlightMode.MISSION, 5.0, "flight mode MISSION")
    total = len(items)
    _wait(lambda: raw.mission_progress().current >= total, 30.0, "the mission's end")
    assert raw.mission_progress().total == total

    last = items[-1]
    pos = _wait(lambda: (p := tel.position()) and p, 2.0, "a position")
    n, e = latlon_to_ned(pos.latitude_deg, pos.longitude_deg, home.latitude_deg,
                         home.longitude_deg)
    goal_n, goal_e = latlon_to_ned(last.x * 1e-7, last.y * 1e-7, home.latitude_deg,
                                   home.longitude_deg)
    assert math.hypot(n - goal_n, e - goal_e) < 0.05
    _wait(lambda: abs((tel.heading().heading_deg - last.param4 + 180) % 360 - 180) < 1.0, 2.0,
          "the final heading")
    _wait(lambda: tel.flight_mode() == FlightMode.HOLD, 5.0, "HOLD after the mission")


def test_a_refused_mavsdk_upload_keeps_the_previous_mission(rig):
    system = rig
    tel, raw = Telemetry(system), MissionRaw(system)
    home = _wait(lambda: (h := tel.home()) and math.isfinite(h.latitude_deg) and h, 10.0,
                 "HOME_POSITION")
    good = _raw_items(home.latitude_deg, home.longitude_deg)
    raw.upload_mission(good)
    # way-points 2 and 3 on the same spot: the planner has no direction between them
    pts = [(it.x, it.y) for it in read_mission_file(builtin_mission("simA"))]
    pts[3] = pts[2]
    with pytest.raises(MissionRawError):
        raw.upload_mission(_raw_items(home.latitude_deg, home.longitude_deg, pts))
    back = raw.download_mission()
    assert [(i.x, i.y) for i in back] == [(i.x, i.y) for i in good]
