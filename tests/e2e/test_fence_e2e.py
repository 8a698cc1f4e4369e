"""The geofence end to end: real `vfo-sim` (lockstep) and `vfo-rt run` processes over loopback,
a pymavlink ground station, the `vfo-rt mission` tool and MAVProxy's `fence` module."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.e2e.test_mavproxy import Console
from vfo_rt.cli.mission_client import MissionTransferError, download, upload
from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.mavlink import modes
from vfo_rt.mission.fence import CMD_CIRCLE_EXC, CMD_POLY_INC, build_fence
from vfo_rt.mission.files import builtin_mission, format_wpl, read_mission_file
from vfo_rt.mission.items import MissionItem
from vfo_rt.testing import GroundStation, Harness, free_port, same_mission, start_service, start_sim

FENCE = mav.MAV_MISSION_TYPE_FENCE
LOCAL = mav.MAV_FRAME_LOCAL_NED
START = "0,-4,3.5"  # the paper's start: SimA's home row
HOME = (-35.363261, 149.165230)  # vfo-sim's default home: the local origin
MAVPROXY = shutil.which("mavproxy.py")
# SimA's polyline keeps 1.0 <= y <= 3.5; its predicted (and driven) path swings out to y 3.80.
TIGHT = [(-4.5, 0.5), (-4.5, 3.6), (2.0, 3.6), (2.0, 0.5)]
LOOSE = [(-4.5, 0.5), (-4.5, 4.5), (2.0, 4.5), (2.0, 0.5)]


def polygon(pts, seq0: int = 0) -> list[MissionItem]:
    return [MissionItem(seq=seq0 + i, frame=LOCAL, command=CMD_POLY_INC, param1=len(pts), x=x,
                        y=y, mission_type=FENCE) for i, (x, y) in enumerate(pts)]


def straight() -> list[MissionItem]:
    return [read_mission_file(builtin_mission("simA"))[0],
            MissionItem(seq=1, frame=LOCAL, command=16, param2=0.05, x=-2.0, y=3.5,
                        param4=math.nan)]


def densified(items: list[MissionItem], step_m: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for a, b in zip(items[:-1], items[1:]):
        n = max(2, int(math.hypot(b.x - a.x, b.y - a.y) / step_m))
        xs.append(np.linspace(a.x, b.x, n))
        ys.append(np.linspace(a.y, b.y, n))
    return np.concatenate(xs), np.concatenate(ys)


@pytest.fixture
def rig():
    procs = Harness()
    gcs = None
    try:
        _sim, port = start_sim(procs, "--lockstep", "--start", START)
        _svc, gport = start_service(procs, port, "--clock", "vehicle", "--rate-hz", "50",
                                    "--no-state")
        gcs = GroundStation(gport, harness=procs)
        gcs.wait_heartbeat()
        yield gcs
    finally:
        if gcs is not None:
            gcs.close()
        procs.close()


def test_straight_segments_inside_but_predicted_path_outside_is_refused(rig):
    gcs = rig
    sim_a = read_mission_file(builtin_mission("simA"))
    tight = build_fence(polygon(TIGHT))
    assert tight.path_breach(*densified(sim_a)) is None  # the straight segments respect it
    upload(gcs.conn, straight())
    upload(gcs.conn, polygon(TIGHT), mission_type=FENCE)
    with pytest.raises(MissionTransferError) as info:
        upload(gcs.conn, sim_a)
    assert info.value.result_code == mav.MAV_MISSION_INVALID
    assert "Mission rejected: predicted path leaves inclusion polygon 1 at (" in str(info.value)
    assert same_mission(download(gcs.conn), straight())  # the mission before is intact
    # ... and the other way round: a fence that the stored mission's path breaks
    upload(gcs.conn, [], mission_type=FENCE)  # clear the fence
    upload(gcs.conn, sim_a)
    with pytest.raises(MissionTransferError) as info:
        upload(gcs.conn, polygon(TIGHT), mission_type=FENCE)
    assert "Fence rejected: the mission's predicted path leaves inclusion polygon 1" in str(
        info.value)
    assert download(gcs.conn, mission_type=FENCE) == []
    upload(gcs.conn, polygon(LOOSE), mission_type=FENCE)  # one it fits in is taken
    assert [(it.x, it.y) for it in download(gcs.conn, mission_type=FENCE)] == LOOSE


def test_a_breach_in_lockstep_stops_the_rover(rig):
    gcs = rig
    assert gcs.ensure_param("FENCE_ENABLE", 0, mav.MAV_PARAM_TYPE_INT8)
    upload(gcs.conn, read_mission_file(builtin_mission("simA")))
    circle = MissionItem(seq=4, frame=LOCAL, command=CMD_CIRCLE_EXC, param1=0.3, x=-1.0, y=1.0,
                         mission_type=FENCE)  # on way-point 2: the path crosses it
    upload(gcs.conn, [*polygon(LOOSE), circle], mission_type=FENCE)
    assert gcs.ensure_param("FENCE_ENABLE", 1, mav.MAV_PARAM_TYPE_INT8)
    assert gcs.wait_text(r"Fence on, but the mission's predicted path leaves exclusion circle 1",
                         5)
    assert gcs.arm().result == mav.MAV_RESULT_ACCEPTED
    assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
    gcs.expect_text(r"Fence breach: inside exclusion circle 1 at \(-?[\d.]+, [\d.]+\) m: HOLD", 60)
    assert any(sev == mav.MAV_SEVERITY_CRITICAL and text.startswith("Fence breach: inside ")
               for sev, text in gcs.severities)
    hb = gcs.expect(["HEARTBEAT"], 5, lambda m: m.get_srcComponent() == 1
                    and m.custom_mode == modes.HOLD)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    fs = gcs.expect(["FENCE_STATUS"], 5)
    assert (fs.breach_status, fs.breach_count, fs.breach_type) == (1, 1, mav.FENCE_BREACH_BOUNDARY)
    # the rover at rest, inside the circle it entered
    gcs.idle(1.0)
    a = gcs.expect(["LOCAL_POSITION_NED"], 3)
    gcs.idle(1.0)
    b = gcs.expect(["LOCAL_POSITION_NED"], 3)
    assert math.hypot(b.x - a.x, b.y - a.y) < 1e-3 and math.hypot(b.vx, b.vy) < 1e-3
    assert math.hypot(b.x + 1.0, b.y - 1.0) < 0.3
    assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_DENIED
    assert gcs.wait_text(r"AUTO: fence breached", 5)


def mission_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vfo_rt.cli", "mission", *args],
                          capture_output=True, text=True, timeout=60)


def qgc_plan() -> dict:
    """A QGroundControl-style .plan about vfo-sim's home: SimB's way-points in lat/lon, an
    inclusion polygon around them, an exclusion polygon and circle away from them, a return
    point. Coordinates on the 1e-7 degree grid, radii and altitudes exact in float32."""
    def ll(n: float, e: float) -> list[float]:
        lat, lon = ned_to_latlon(n, e, *HOME)
        return [round(lat, 7), round(lon, 7)]

    def row(k: int, it: MissionItem) -> dict:
        if it.command != mav.MAV_CMD_NAV_WAYPOINT:  # DO_SET_REVERSE: no position
            return {"autoContinue": True, "command": it.command, "doJumpId": k, "frame": 2,
                    "params": [it.param1, 0, 0, 0, 0, 0, 0], "type": "SimpleItem"}
        return {"AMSLAltAboveTerrain": None, "Altitude": 0, "AltitudeMode": 1,
                "autoContinue": True, "command": 16, "doJumpId": k, "frame": 3,
                "params": [0, it.param2, 0, it.param4 if it.param4 else None,
                           *ll(it.x, it.y), 0], "type": "SimpleItem"}

    sim_b = read_mission_file(builtin_mission("simB"))
    items = [row(k, it) for k, it in enumerate(sim_b[1:], start=1)]
    return {
        "fileType": "Plan", "groundStation": "QGroundControl", "version": 1,
        "geoFence": {
            "circles": [{"circle": {"center": ll(30.0, 30.0), "radius": 5.5},
                         "inclusion": False, "version": 1}],
            "polygons": [
                {"inclusion": True, "polygon": [ll(-20, -20), ll(-20, 20), ll(20, 20),
                                                ll(20, -20)], "version": 1},
                {"inclusion": False, "polygon": [ll(10, 10), ll(10, 12), ll(12, 11)],
                 "version": 1},
            ],
            "breachReturn": [*ll(1.0, 1.0), 10.0],
            "version": 2,
        },
        "mission": {"cruiseSpeed": 0.4, "firmwareType": 3, "hoverSpeed": 0.4, "items": items,
                    "plannedHomePosition": [HOME[0], HOME[1], 0], "vehicleType": 10,
                    "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


def test_a_qgc_plan_with_a_geofence_round_trips_through_the_mission_tool(tmp_path):
    procs = Harness()
    try:
        _sim, port = start_sim(procs, "--lockstep")
        gport = free_port()
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}", "--gcs",
                     f"udpout:127.0.0.1:{gport}", "--clock", "vehicle", "--no-state"])
        url = f"udpin:127.0.0.1:{gport}"
        plan = qgc_plan()
        src = tmp_path / "qgc.plan"
        src.write_text(json.dumps(plan, indent=4))
        r = mission_cli("upload", str(src), "--connect", url)
        assert r.returncode == 0, r.stderr
        assert "and 9 fence items" in r.stderr
        out = tmp_path / "down.plan"
        r = mission_cli("download", str(out), "--connect", url)
        assert r.returncode == 0, r.stderr
        got = json.loads(out.read_text())
        assert got["geoFence"] == plan["geoFence"]
        for a, b in zip(got["mission"]["items"], plan["mission"]["items"], strict=True):
            assert a["command"] == b["command"] and a["params"][4:6] == b["params"][4:6]
        # a fence the plan's own mission leaves is refused before anything is sent
        bad = json.loads(json.dumps(plan))
        bad["geoFence"]["polygons"][0]["polygon"][1] = bad["geoFence"]["polygons"][0]["polygon"][3]
        src.write_text(json.dumps(bad))
        r = mission_cli("upload", str(src), "--connect", url)
        assert r.returncode == 2 and "Fence rejected: item 0: inclusion polygon 1" in r.stderr
    finally:
        procs.close()


def small_plan(wps: list[tuple[float, float]], box: tuple[float, float, float, float]) -> str:
    """A .plan about vfo-sim's home: way-points (north, east m) and one inclusion box
    (n0, n1, e0, e1)."""
    def ll(n: float, e: float) -> list[float]:
        return [round(v, 7) for v in ned_to_latlon(n, e, *HOME)]

    n0, n1, e0, e1 = box
    items = [{"autoContinue": True, "command": 16, "doJumpId": k, "frame": 3,
              "params": [0, 0.05, 0, None, *ll(n, e), 0], "type": "SimpleItem"}
             for k, (n, e) in enumerate(wps, start=1)]
    return json.dumps({
        "fileType": "Plan", "version": 1,
        "geoFence": {"circles": [], "version": 2, "polygons": [
            {"inclusion": True, "version": 1,
             "polygon": [ll(n0, e0), ll(n0, e1), ll(n1, e1), ll(n1, e0)]}]},
        "mission": {"items": items, "plannedHomePosition": [HOME[0], HOME[1], 0], "version": 2}})


def test_a_plan_replacing_a_clashing_mission_and_fence_is_uploaded_in_an_order_that_works(
        tmp_path):
    procs = Harness()
    try:
        _sim, port = start_sim(procs, "--lockstep")  # at the origin, facing north
        gport = free_port()
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}", "--gcs",
                     f"udpout:127.0.0.1:{gport}", "--clock", "vehicle", "--no-state"])
        url = f"udpin:127.0.0.1:{gport}"
        a, b = tmp_path / "a.plan", tmp_path / "b.plan"
        a.write_text(small_plan([(2.0, 0.0), (2.0, 2.0)], (-3.0, 3.0, -3.0, 3.0)))
        # b's mission leaves a's box, a's mission leaves b's corridor
        b.write_text(small_plan([(10.0, 0.0)], (-3.0, 12.0, -1.0, 1.0)))
        r = mission_cli("upload", str(a), "--connect", url)
        assert r.returncode == 0, r.stderr
        r = mission_cli("upload", str(b), "--connect", url)
        assert r.returncode == 0, r.stderr
        assert "mission cleared first" in r.stderr
        out = tmp_path / "down.plan"
        assert mission_cli("download", str(out), "--connect", url).returncode == 0
        got, want = json.loads(out.read_text()), json.loads(b.read_text())
        assert got["geoFence"]["polygons"] == want["geoFence"]["polygons"]
        assert [i["params"][4:6] for i in got["mission"]["items"]] == [
            i["params"][4:6] for i in want["mission"]["items"]]
    finally:
        procs.close()


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install .[gcs])")
def test_mavproxy_fence_module_uploads_and_lists(tmp_path):
    fence = [MissionItem(seq=i, frame=mav.MAV_FRAME_GLOBAL, command=CMD_POLY_INC, param1=4,
                         x=lat, y=lon, mission_type=FENCE)
             for i, (lat, lon) in enumerate(ned_to_latlon(n, e, *HOME) for n, e in LOOSE)]
    path = tmp_path / "fence.txt"
    path.write_text(format_wpl(fence))
    procs = Harness()
    mp = None
    try:
        _sim, port = start_sim(procs, "--lockstep")
        gport = free_port()
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}",
                     "--gcs", f"udpout:127.0.0.1:{gport}", "--clock", "vehicle", "--no-state"])
        mp = subprocess.Popen(
            [MAVPROXY, f"--master=udpin:127.0.0.1:{gport}", "--nowait",
             f"--state-basedir={tmp_path}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=tmp_path)
        con = Console(mp)
        con.expect("Detected vehicle 1:1", 30)
        time.sleep(1.0)  # let its start-up requests settle
        con.send(f"fence load {path}")
        con.expect("Sent all 4 fence items", 15)
        con.send("fence list")
        listed = [con.expect("5001 0 ", 15).split() for _ in LOOSE]
        for row, it in zip(listed, fence, strict=True):  # MAVProxy truncates to 1e-7 degrees
            assert abs(float(row[2]) - it.x) < 2e-7 and abs(float(row[3]) - it.y) < 2e-7, row
            assert row[5] == "p1=4.0"
    finally:
        if mp is not None:
            mp.kill()
            mp.wait(5)
            mp.stdout.close()
            mp.stdin.close()
        procs.close()
