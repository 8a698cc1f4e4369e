"""One answer to a bad mission wherever it enters: `vfo-rt plan`, `vfo-rt mission upload` and a
raw pymavlink upload to a real `vfo-rt run` (with `vfo-sim` under it) refuse a NaN latitude and
a way-point 4000 km from home in the same words, and the mission flown before stays active."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.mission.files import parse_wpl, read_mission_file, write_mission_file
from vfo_rt.mission.items import MissionItem, to_mission_item, to_mission_item_int
from vfo_rt.testing import Harness, free_port, start_sim

ROOT = Path(__file__).resolve().parents[2]


HOME = (-35.363261, 149.165230, 584.0)  # vfo-sim's default home: the local origin
NAN_TEXT = "Mission rejected: item 2: latitude nan is not a finite number"
FAR_TEXT = ("Mission rejected: item 2: way-point 4000.0 km from home, over the 5.0 km limit "
            "(VFO_MAX_DIST)")


def _latlon(north_m: float, east_m: float) -> tuple[float, float]:
    return ned_to_latlon(north_m, east_m, HOME[0], HOME[1])


def _plan_doc(points: list[tuple[float | None, float]]) -> str:
    items = [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
              "doJumpId": k, "params": [0, 0, 0, None, lat, lon, 0]}
             for k, (lat, lon) in enumerate(points, start=1)]
    return json.dumps({"fileType": "Plan", "version": 1, "mission": {
        "items": items, "plannedHomePosition": list(HOME)}})


def _missions(tmp_path: Path) -> dict[str, Path]:
    good = [_latlon(3.0, 0.0), _latlon(3.0, 3.0), _latlon(6.0, 3.0)]
    far_lat, far_lon = _latlon(4.0e6 + 10.0, 0.0)  # 4000.01 km north: "4000.0 km"
    out = {}
    for name, pts in (("good", good), ("nan", [good[0], (None, good[1][1]), good[2]]),
                      ("far", [good[0], (far_lat, far_lon), good[2]])):
        out[name] = tmp_path / f"{name}.plan"
        out[name].write_text(_plan_doc(pts))
    return out


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vfo_rt.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def _items_of(path: Path) -> list[MissionItem]:
    return read_mission_file(path)


def _raw_upload(conn, items: list[MissionItem], timeout_s: float = 10.0) -> tuple[int, str]:
    """The mission protocol by hand, answering every request with a float MISSION_ITEM (which,
    unlike MISSION_ITEM_INT, can carry a NaN). Returns the ACK's result and the STATUSTEXT that
    followed, its chunks joined."""
    conn.mav.mission_count_send(1, 1, len(items), mav.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + timeout_s
    result: int | None = None
    chunks: dict[int, list[str]] = {}
    while time.monotonic() < deadline:
        m = conn.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK",
                                  "STATUSTEXT"], blocking=True, timeout=0.2)
        if m is None or m.get_srcSystem() != 1:
            continue
        t = m.get_type()
        if t in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            conn.mav.send(to_mission_item(items[m.seq], 1, 1))
        elif t == "MISSION_ACK":
            result = int(m.type)
        elif t == "STATUSTEXT" and result is not None:
            text = m.text.rstrip("\x00")
            if not m.id:
                return result, text
            chunks.setdefault(m.id, []).append(text)
            if len(text) < 50:
                return result, "".join(chunks[m.id])
    raise AssertionError(f"no MISSION_ACK and STATUSTEXT (result {result})")


def _download(url: str, tmp_path: Path) -> list[MissionItem]:
    r = _cli("mission", "download", "--connect", url)
    assert r.returncode == 0, r.stderr
    return parse_wpl(r.stdout)


def _same(a: list[MissionItem], b: list[MissionItem]) -> bool:
    rows = [[(i.command, round(i.x, 6), round(i.y, 6)) for i in m[1:]] for m in (a, b)]
    return rows[0] == rows[1]


@pytest.fixture
def service():
    """vfo-sim + vfo-rt run; a link for the mission tool (the service sends to its udpin port)
    and one for the raw ground station (the service listens)."""
    procs = Harness()
    try:
        _sim, port = start_sim(procs, "--lockstep")
        tool_port, raw_port = free_port(), free_port()
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}",
                     "--gcs", f"udpout:127.0.0.1:{tool_port}",
                     "--gcs", f"udpin:127.0.0.1:{raw_port}", "--clock", "vehicle", "--no-state"])
        raw = mavutil.mavlink_connection(f"udpout:127.0.0.1:{raw_port}", source_system=250,
                                         source_component=190)
        try:
            deadline = time.monotonic() + 20
            while raw.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is None:
                raw.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                assert time.monotonic() < deadline, "no heartbeat from the service"
            yield f"udpin:127.0.0.1:{tool_port}", raw
        finally:
            raw.close()
    finally:
        procs.close()


def test_nan_and_far_waypoints_refused_alike_everywhere(service, tmp_path: Path) -> None:
    url, raw = service
    files = _missions(tmp_path)
    r = _cli("mission", "upload", str(files["good"]), "--connect", url)
    assert r.returncode == 0, r.stderr
    good = _download(url, tmp_path)
    assert _same(good, _items_of(files["good"]))

    for name, text in (("nan", NAN_TEXT), ("far", FAR_TEXT)):
        plan = _cli("plan", str(files[name]))
        assert plan.returncode == 2
        assert plan.stderr.strip() == f"vfo-rt: {files[name]}: {text}"

        up = _cli("mission", "upload", str(files[name]), "--connect", url)
        assert up.returncode == 2, up.stderr
        assert f"{files[name]}: {text} (MAV_MISSION_INVALID_PARAM5_X); nothing sent" in up.stderr
        assert _same(_download(url, tmp_path), good)

        result, said = _raw_upload(raw, _items_of(files[name]))
        assert result == mav.MAV_MISSION_INVALID_PARAM5_X
        assert said == text
        assert _same(_download(url, tmp_path), good)

    # Sent anyway (--no-check), the service's own refusal reaches the user in the same words.
    up = _cli("mission", "upload", str(files["far"]), "--connect", url, "--no-check")
    assert up.returncode == 1
    assert f'the vehicle says: "{FAR_TEXT}"' in up.stderr, up.stderr
    assert _same(_download(url, tmp_path), good)


def test_nan_sent_as_mission_item_int_arrives_as_the_equator_and_is_refused(service) -> None:
    """MISSION_ITEM_INT cannot carry a NaN (a careless tool sends 0): the distance limit catches
    the equator, 3900 km from home, where it used to become a way-point."""
    _url, raw = service
    _lat, lon = _latlon(3.0, 0.0)
    equator_km = math.radians(-HOME[0]) * 6378137.0 / 1000.0  # the flat-earth distance, ~3937
    rows = [MissionItem(0, mav.MAV_FRAME_GLOBAL, 16, x=HOME[0], y=HOME[1]),
            MissionItem(1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, x=math.nan, y=lon)]
    assert to_mission_item_int(rows[1], 1, 1).x == 0
    raw.mav.mission_count_send(1, 1, 2, mav.MAV_MISSION_TYPE_MISSION)
    deadline = time.monotonic() + 10
    said = ""
    while time.monotonic() < deadline and "VFO_MAX_DIST" not in said:
        m = raw.recv_match(type=["MISSION_REQUEST_INT", "STATUSTEXT"], blocking=True, timeout=0.2)
        if m is None:
            continue
        if m.get_type() == "MISSION_REQUEST_INT":
            raw.mav.send(to_mission_item_int(rows[m.seq], 1, 1))
        else:
            said += m.text.rstrip("\x00")
    assert said == (f"Mission rejected: item 1: way-point {equator_km:.1f} km from home, over "
                    "the 5.0 km limit (VFO_MAX_DIST)")


def _texts_until(conn, pattern: str, timeout_s: float = 5.0) -> str:
    """STATUSTEXTs from the vehicle, chunks joined, until one contains `pattern`."""
    deadline = time.monotonic() + timeout_s
    chunks: dict[int, str] = {}
    while time.monotonic() < deadline:
        m = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if m is None or m.get_srcSystem() != 1:
            continue
        text = m.text.rstrip("\x00")
        if m.id:
            chunks[m.id] = chunks.get(m.id, "") + text
            if len(text) == 50:
                continue
            text = chunks.pop(m.id)
        if pattern in text:
            return text
    raise AssertionError(f"no STATUSTEXT with {pattern!r}")


def test_unsupported_commands_named_and_plan_cruise_speed(service, tmp_path: Path) -> None:
    url, raw = service
    good = _missions(tmp_path)["good"]
    assert _cli("mission", "upload", str(good), "--connect", url).returncode == 0
    items = _items_of(good)
    loiter = [items[0], items[1],
              MissionItem(2, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_CMD_NAV_LOITER_TIME,
                          param1=5.0, x=items[1].x, y=items[1].y), items[3].with_seq(3)]
    f = tmp_path / "loiter.waypoints"
    write_mission_file(f, loiter)
    text = ("Mission rejected: item 2: MAV_CMD_NAV_LOITER_TIME (19) not supported; supported: "
            "MAV_CMD_NAV_WAYPOINT (16), MAV_CMD_DO_CHANGE_SPEED (178), MAV_CMD_DO_SET_REVERSE "
            "(194)")
    plan = _cli("plan", str(f))
    assert plan.returncode == 2 and plan.stderr.strip() == f"vfo-rt: {f}: {text}"
    up = _cli("mission", "upload", str(f), "--connect", url)
    assert up.returncode == 2
    assert f"{f}: {text} (MAV_MISSION_UNSUPPORTED); nothing sent" in up.stderr
    result, said = _raw_upload(raw, loiter)
    assert (result, said) == (mav.MAV_MISSION_UNSUPPORTED, text)
    assert _same(_download(url, tmp_path), items)

    # A command the service does not handle is named, in one STATUSTEXT.
    raw.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LOITER_TIME, 0, 5, 0, 0, 0, 0, 0, 0)
    said = _texts_until(raw, "unsupported")
    assert said == "MAV_CMD_NAV_LOITER_TIME (19) unsupported"

    # A downloaded .plan carries the vehicle's cruise speed (WP_SPEED), not 1.
    raw.mav.param_set_send(1, 1, b"WP_SPEED", 0.7, mav.MAV_PARAM_TYPE_REAL32)
    assert raw.recv_match(type="PARAM_VALUE", blocking=True, timeout=5) is not None
    out = tmp_path / "down.plan"
    r = _cli("mission", "download", str(out), "--connect", url)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())["mission"]
    assert doc["cruiseSpeed"] == pytest.approx(0.7) and doc["hoverSpeed"] == pytest.approx(0.7)
