"""The .tlog writer reads back with pymavlink's log reader; record_links records both
directions, as an observer of the links."""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.links import open_link
from vfo_rt.io.tlog import TlogWriter, record_links

T0 = 1_700_000_000.25  # an arbitrary Unix time, s


def _read_all(path: Path) -> list:
    mlog = mavutil.mavlink_connection(str(path))
    out = []
    try:
        while (m := mlog.recv_match()) is not None:
            out.append(m)
    finally:
        mlog.close()
    return out


def _packed(enc: mav.MAVLink) -> list[tuple[mav.MAVLink_message, bytes]]:
    msgs = [
        mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                      mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 3),
        mav.MAVLink_local_position_ned_message(1234, 1.5, -2.25, 0.0, 0.4, 0.0, 0.0),
        mav.MAVLink_attitude_message(1234, 0.0, 0.0, 0.75, 0.0, 0.0, 0.1),
        mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, b"Reached waypoint #2 at 12.90 s"),
    ]
    return [(m, bytes(m.pack(enc))) for m in msgs]


def test_frames_read_back_with_their_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    enc = mav.MAVLink(None, 1, 1)
    frames = _packed(enc)
    with TlogWriter(path) as w:
        for k, (_m, buf) in enumerate(frames):
            w.write_frame(buf, T0 + 0.1 * k)
    raw = path.read_bytes()
    # Layout: 8-byte big-endian microseconds, then the frame, back to back.
    assert struct.unpack(">Q", raw[:8])[0] == round(T0 * 1e6)
    assert raw[8:8 + len(frames[0][1])] == frames[0][1]
    assert len(raw) == sum(8 + len(b) for _m, b in frames)

    got = _read_all(path)
    assert [m.get_type() for m in got] == [m.get_type() for m, _b in frames]
    for k, m in enumerate(got):
        assert m._timestamp == pytest.approx(T0 + 0.1 * k, abs=2e-6)
        assert m.get_srcSystem() == 1
    assert got[1].x == pytest.approx(1.5) and got[1].y == pytest.approx(-2.25)
    assert got[2].yaw == pytest.approx(0.75)
    assert got[3].text == "Reached waypoint #2 at 12.90 s"


def test_recv_match_filters_by_type(tmp_path: Path) -> None:
    path = tmp_path / "f.tlog"
    enc = mav.MAVLink(None, 1, 1)
    with TlogWriter(path) as w:
        for _ in range(3):
            for _m, buf in _packed(enc):
                w.write_frame(buf, T0)
    mlog = mavutil.mavlink_connection(str(path))
    n = 0
    while mlog.recv_match(type="ATTITUDE") is not None:
        n += 1
    mlog.close()
    assert n == 3


@pytest.mark.skipif(shutil.which("mavlogdump.py") is None, reason="mavlogdump.py not on PATH")
def test_mavlogdump_reads_it(tmp_path: Path) -> None:
    path = tmp_path / "d.tlog"
    enc = mav.MAVLink(None, 1, 1)
    with TlogWriter(path) as w:
        for _m, buf in _packed(enc):
            w.write_frame(buf, T0)
    out = subprocess.run([sys.executable, shutil.which("mavlogdump.py"), "--types", "ATTITUDE",
                          str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ATTITUDE" in out.stdout and "0.75" in out.stdout


def test_writer_after_close_is_a_no_op(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path / "c.tlog")
    w.close()
    w.write_frame(b"\xfd\x00", T0)  # must not raise: the service may still be sending
    assert w.closed and (tmp_path / "c.tlog").stat().st_size == 0


def _poll_until(link, n: int, timeout_s: float = 2.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += link.poll(time.monotonic())
        time.sleep(0.002)
    return got


def test_record_links_records_sent_and_received(tmp_path: Path) -> None:
    ids = {"source_system": 1, "source_component": 1}
    peer_ids = {"source_system": 255, "source_component": 190}
    gcs = open_link("udpin:127.0.0.1:0", **ids)
    gport = gcs.local_address[1]
    vehicle = open_link("udpin:127.0.0.1:0", **ids)
    vport = vehicle.local_address[1]
    gcs_peer = open_link(f"udpout:127.0.0.1:{gport}", **peer_ids)
    fw_peer = open_link(f"udpout:127.0.0.1:{vport}", **{"source_system": 1,
                                                        "source_component": 191})
    lonely = open_link("udpin:127.0.0.1:0", **ids)  # no peer ever: its sends are dropped
    path = tmp_path / "svc.tlog"
    writer = record_links([vehicle, gcs, lonely], path)
    try:
        # In: a GCS heartbeat and a firmware odometry-ish message.
        gcs_peer.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                                    0, 0, 4, 3))
        fw_peer.send(mav.MAVLink_attitude_message(20, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0))
        assert [m.get_type() for m in _poll_until(gcs, 1)] == ["HEARTBEAT"]
        assert [m.get_type() for m in _poll_until(vehicle, 1)] == ["ATTITUDE"]
        # Out: through send(), through link.mav directly, and one with no peer (not logged).
        gcs.send(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, b"hello"))
        vehicle.mav.send(mav.MAVLink_set_position_target_local_ned_message(
            20, 1, 1, mav.MAV_FRAME_BODY_NED, 0, 0, 0, 0, 0.4, 0, 0, 0, 0, 0, 0, 0.2))
        assert lonely.send(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, b"lost")) is False
        vehicle.close()
        gcs.close()
        assert not writer.closed  # open while one recorded link still is
        lonely.close()
        assert writer.closed  # as the service closes its links
    finally:
        for link in (gcs, vehicle, gcs_peer, fw_peer, lonely):
            link.close()
    assert writer.closed
    got = _read_all(path)
    assert [m.get_type() for m in got] == [
        "HEARTBEAT", "ATTITUDE", "STATUSTEXT", "SET_POSITION_TARGET_LOCAL_NED"]
    assert got[0].get_srcSystem() == 255 and got[1].get_srcComponent() == 191
    assert got[3].vx == pytest.approx(0.4) and got[3].yaw_rate == pytest.approx(0.2)
    now = time.time()
    assert all(now - 60 < m._timestamp <= now + 1 for m in got)
