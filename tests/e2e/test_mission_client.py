"""Mission client against a minimal vehicle on UDP loopback, and the `vfo-rt mission` CLI."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt import cli
from vfo_rt.cli.mission_client import (
    MissionTransferError,
    clear,
    connect,
    download,
    upload,
    wait_heartbeat,
)
from vfo_rt.mission.files import builtin_mission, parse_wpl, read_mission_file
from vfo_rt.mission.items import MissionItem, from_mavlink, to_mission_item, to_mission_item_int

MAX_RUN_S = 15.0  # a vehicle thread never outlives this, whatever a test does
GCS = (255, 190)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeVehicle(threading.Thread):
    """The vehicle side of the mission protocol, just enough to talk to: sends heartbeats to the
    ground station's udpin port and serves one mission list. Knobs simulate misbehaviour."""

    def __init__(
        self,
        port: int,
        *,
        nack: int | None = None,
        legacy: bool = False,
        ignore_counts: int = 0,
        mute: bool = False,
        text: str | None = None,
    ) -> None:
        super().__init__(daemon=True)
        self.conn = connect(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.nack, self.legacy, self.ignore_counts, self.mute = nack, legacy, ignore_counts, mute
        self.text = text  # a STATUSTEXT sent right after each final MISSION_ACK, as vfo-rt does
        self.chunks: list[Any] = []  # ... or these (a chunked long STATUSTEXT)
        self.mission: list[MissionItem] = []
        self.received: list[str] = []
        self._incoming: list[MissionItem] = []
        self._expected = 0
        self._halt = threading.Event()

    def run(self) -> None:
        end = time.monotonic() + MAX_RUN_S
        next_beat = 0.0
        while not self._halt.is_set() and time.monotonic() < end:
            if time.monotonic() >= next_beat:
                self.conn.mav.heartbeat_send(
                    mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4
                )
                next_beat = time.monotonic() + 0.1
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.received.append(msg.get_type())
                if not self.mute:
                    self._handle(msg)
        self.conn.close()

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)

    def _send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def _ack(self, result: int) -> None:
        self._send(mav.MAVLink_mission_ack_message(*GCS, result, 0))
        if self.text is not None:
            self._send(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, self.text.encode()))
        for chunk in self.chunks:
            self._send(chunk)

    def _request(self, seq: int) -> None:
        cls = (
            mav.MAVLink_mission_request_message
            if self.legacy
            else (mav.MAVLink_mission_request_int_message)
        )
        self._send(cls(*GCS, seq, 0))

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "MISSION_COUNT":
            if self.ignore_counts > 0:
                self.ignore_counts -= 1
            elif self.nack is not None:
                self._ack(self.nack)
            elif msg.count == 0:
                self.mission = []
                self._ack(mav.MAV_MISSION_ACCEPTED)
            else:
                self._expected, self._incoming = msg.count, []
                self._request(0)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            if msg.seq == len(self._incoming):
                self._incoming.append(from_mavlink(msg))
            if len(self._incoming) == self._expected:
                self.mission = self._incoming
                self._ack(mav.MAV_MISSION_ACCEPTED)
            else:
                self._request(len(self._incoming))
        elif kind == "MISSION_REQUEST_LIST":
            self._send(mav.MAVLink_mission_count_message(*GCS, len(self.mission), 0))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            encode = to_mission_item if self.legacy else to_mission_item_int
            self._send(encode(self.mission[msg.seq], *GCS))
        elif kind == "MISSION_CLEAR_ALL":
            if self.nack is not None:
                self._ack(self.nack)
            else:
                self.mission = []
                self._ack(mav.MAV_MISSION_ACCEPTED)


@pytest.fixture
def port() -> int:
    return _free_udp_port()


@pytest.fixture
def vehicle_factory(port: int) -> Iterator[Callable[..., FakeVehicle]]:
    started: list[FakeVehicle] = []

    def start(**kw: Any) -> FakeVehicle:
        v = FakeVehicle(port, **kw)
        v.start()
        started.append(v)
        return v

    yield start
    for v in started:
        v.stop()


@pytest.fixture
def gcs(port: int) -> Iterator[Any]:
    conn = connect(f"udpin:127.0.0.1:{port}")
    yield conn
    conn.close()


@pytest.fixture
def vehicle(vehicle_factory: Callable[..., FakeVehicle], gcs: Any) -> FakeVehicle:
    v = vehicle_factory()
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    return v


def _eventually(predicate: Callable[[], bool], timeout_s: float = 1.0) -> bool:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def _f32(items: list[MissionItem]) -> list[MissionItem]:
    """Items as the float32 wire fields hold them (x/y travel as exact scaled integers)."""
    names = ("param1", "param2", "param3", "param4", "z")
    return [replace(i, **{n: float(np.float32(getattr(i, n))) for n in names}) for i in items]


def _mission(n: int) -> list[MissionItem]:
    home = MissionItem(0, mav.MAV_FRAME_LOCAL_NED, 16, x=-4.0, y=3.5)
    return [home] + [
        MissionItem(i, mav.MAV_FRAME_LOCAL_NED, 16, param2=0.005, x=0.25 * i, y=-0.5 * i)
        for i in range(1, n)
    ]


def test_upload_then_download_round_trips(gcs: Any, vehicle: FakeVehicle) -> None:
    items = read_mission_file(builtin_mission("simB"))
    upload(gcs, items)
    assert [(m.command, m.x, m.y) for m in vehicle.mission] == [
        (i.command, i.x, i.y) for i in items
    ]
    back = download(gcs)
    assert _f32(back) == _f32(items)
    # float32 on the wire is reported as its shortest decimal: 0.005, not 0.004999999888
    assert {b.param2 for b in back[1:] if b.command == 16} == {0.005}
    assert _eventually(lambda: vehicle.received.count("MISSION_ACK") == 1)  # download done


def test_progress_is_reported(gcs: Any, vehicle: FakeVehicle) -> None:
    up: list[tuple[int, int]] = []
    upload(gcs, _mission(30), progress=lambda d, t: up.append((d, t)))
    assert up[-1] == (30, 30) and [d for d, _ in up] == sorted(d for d, _ in up)
    assert all(t == 30 for _, t in up) and len(up) >= 29
    down: list[tuple[int, int]] = []
    download(gcs, progress=lambda d, t: down.append((d, t)))
    assert down == [(i, 30) for i in range(1, 31)]


def test_upload_500_items_is_fast(gcs: Any, vehicle: FakeVehicle) -> None:
    items = _mission(500)
    start = time.perf_counter()
    upload(gcs, items)
    elapsed = time.perf_counter() - start
    assert len(vehicle.mission) == 500
    assert elapsed < 1.0, f"500 items took {elapsed:.3f} s"  # ~0.1 s on a quiet machine


def test_clear(gcs: Any, vehicle: FakeVehicle) -> None:
    upload(gcs, _mission(3))
    clear(gcs)
    assert vehicle.mission == [] and download(gcs) == []


def test_legacy_mission_request_is_answered_with_mission_item(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    v = vehicle_factory(legacy=True)
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    items = _mission(4)
    upload(gcs, items)
    assert "MISSION_ITEM" in v.received and "MISSION_ITEM_INT" not in v.received
    assert [(m.x, m.y) for m in v.mission] == [(i.x, i.y) for i in items]
    assert download(gcs) == items


def test_nack_surfaces_with_result_name(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    vehicle_factory(nack=mav.MAV_MISSION_INVALID)
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    with pytest.raises(MissionTransferError) as info:
        upload(gcs, _mission(3))
    assert info.value.result_code == mav.MAV_MISSION_INVALID
    assert info.value.result_name == "MAV_MISSION_INVALID"
    assert "MAV_MISSION_INVALID" in str(info.value)
    with pytest.raises(MissionTransferError, match="MAV_MISSION_INVALID"):
        clear(gcs)


def test_mission_count_is_resent_when_no_request_comes(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    v = vehicle_factory(ignore_counts=2)
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    upload(gcs, _mission(3), timeout_s=0.1)
    assert v.received.count("MISSION_COUNT") == 3 and len(v.mission) == 3


def test_silent_vehicle_times_out_bounded(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    v = vehicle_factory(mute=True)
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    start = time.monotonic()
    for op in (
        lambda: upload(gcs, _mission(2), timeout_s=0.05, retries=2),
        lambda: download(gcs, timeout_s=0.05, retries=2),
        lambda: clear(gcs, timeout_s=0.05, retries=2),
    ):
        with pytest.raises(MissionTransferError) as info:
            op()
        assert info.value.result_code is None
    assert time.monotonic() - start < 2.0
    assert v.received.count("MISSION_COUNT") == 3  # first try + 2 retries


def test_wait_heartbeat_ignores_other_systems(gcs: Any, vehicle: FakeVehicle) -> None:
    start = time.monotonic()
    assert wait_heartbeat(gcs, 7, 0.3) is None
    assert 0.25 < time.monotonic() - start < 1.0


# --- CLI -------------------------------------------------------------------------------------


def _cli(port: int, *args: str) -> int:
    return cli.main(["mission", *args, "--connect", f"udpin:127.0.0.1:{port}", "--timeout", "3"])


def test_cli_bad_file_exits_2_and_sends_nothing(
    tmp_path: Path,
    port: int,
    vehicle_factory: Callable[..., FakeVehicle],
    capsys: pytest.CaptureFixture[str],
) -> None:
    v = vehicle_factory()
    bad = tmp_path / "bad.waypoints"
    bad.write_text("QGC WPL 110\n0\t0\t1\t16\t0\t0\t0\t0\t-4\t3.5\t0\t1\n1\t0\t1\t16\t0\n")
    assert _cli(port, "upload", str(bad)) == 2
    err = capsys.readouterr().err
    assert "bad.waypoints:3: expected 12 fields, got 5" in err
    time.sleep(0.1)  # anything sent would have arrived by now
    assert v.received == []


def test_cli_upload_and_download_to_stdout(
    port: int, vehicle_factory: Callable[..., FakeVehicle], capsys: pytest.CaptureFixture[str]
) -> None:
    v = vehicle_factory()
    assert _cli(port, "upload", "simA") == 0
    assert len(v.mission) == 6
    capsys.readouterr()
    assert _cli(port, "download") == 0
    out = capsys.readouterr().out
    assert _f32(parse_wpl(out)) == _f32(read_mission_file(builtin_mission("simA")))


def test_cli_download_to_plan_file_and_clear(
    tmp_path: Path, port: int, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    v = vehicle_factory()
    assert _cli(port, "upload", "simB") == 0
    target = tmp_path / "got.plan"
    assert _cli(port, "download", str(target)) == 0
    got = read_mission_file(target)
    assert [(i.command, i.x, i.y) for i in got[1:]] == [
        (m.command, m.x, m.y) for m in v.mission[1:]
    ]
    assert _cli(port, "clear") == 0 and v.mission == []


def test_cli_no_heartbeat_exits_1(port: int, capsys: pytest.CaptureFixture[str]) -> None:
    url = f"udpin:127.0.0.1:{port}"
    assert cli.main(["mission", "clear", "--connect", url, "--timeout", "0.2"]) == 1
    assert f"no heartbeat from system 1 on {url} within 0.2 s" in capsys.readouterr().err


def test_refusal_carries_the_vehicles_reason(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    vehicle_factory(nack=mav.MAV_MISSION_INVALID, text="Mission rejected: item 2: duplicate")
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    with pytest.raises(MissionTransferError) as info:
        upload(gcs, _mission(3))
    assert info.value.result_code == mav.MAV_MISSION_INVALID
    assert 'the vehicle says: "Mission rejected: item 2: duplicate"' in str(info.value)


def test_long_reasons_are_reassembled_from_chunks(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    from vfo_rt.mavlink.types import statustext

    reason = "Mission rejected: item 7: coincides with the previous way-point (0.000 m apart)"
    vehicle = vehicle_factory(nack=mav.MAV_MISSION_INVALID)
    vehicle.chunks = [o.msg for o in statustext(mav.MAV_SEVERITY_WARNING, reason)]
    assert len(vehicle.chunks) == 2
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    with pytest.raises(MissionTransferError) as info:
        upload(gcs, _mission(3))
    assert f'the vehicle says: "{reason}"' in str(info.value)


def test_an_unrelated_info_text_is_not_taken_for_the_reason(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    """vfo-rt says its stream rate as INFO now and then; a refusal comes as a warning. Seen in
    CI: the rate line, arriving first, was shown as the reason of a refused upload."""
    from vfo_rt.mavlink.types import statustext

    reason = "Mission rejected: item 2: coincides with the previous way-point"
    vehicle = vehicle_factory(nack=mav.MAV_MISSION_INVALID)
    vehicle.chunks = [o.msg for o in (*statustext(mav.MAV_SEVERITY_INFO, "Pose 50 Hz via ODOMETRY"),
                                      *statustext(mav.MAV_SEVERITY_WARNING, reason))]
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    with pytest.raises(MissionTransferError) as info:
        upload(gcs, _mission(3))
    assert f'the vehicle says: "{reason}"' in str(info.value)


def test_accepted_upload_returns_what_the_vehicle_said(
    gcs: Any, vehicle_factory: Callable[..., FakeVehicle]
) -> None:
    vehicle = vehicle_factory(text="Mission: 2 WP, predicted 9.0 s")
    assert wait_heartbeat(gcs, 1, 3.0) is not None
    said = upload(gcs, _mission(3), said_wait_s=2.0)  # the text follows the ACK
    assert said == ["Mission: 2 WP, predicted 9.0 s"]
    assert len(vehicle.mission) == 3


def test_cli_nack_exits_1(
    port: int, vehicle_factory: Callable[..., FakeVehicle], capsys: pytest.CaptureFixture[str]
) -> None:
    vehicle_factory(nack=mav.MAV_MISSION_NO_SPACE)
    assert _cli(port, "upload", "simA") == 1
    assert "MAV_MISSION_NO_SPACE" in capsys.readouterr().err


def test_nan_params_survive_the_wire(gcs: Any, vehicle: FakeVehicle) -> None:
    items = [
        MissionItem(0, 0, 16, x=47.3977419, y=8.5455938, z=488.0),
        MissionItem(1, 3, 16, param4=math.nan, x=47.3980001, y=8.5461234, z=10.0),
    ]
    upload(gcs, items)
    back = download(gcs)
    assert math.isnan(back[1].param4)
    assert (back[1].x, back[1].y, back[0].z) == (47.3980001, 8.5461234, 488.0)
