"""End to end against ArduPilot Rover's real SITL (../shared/ardupilot, or $VFO_RT_ARDUPILOT).

- `vfo-rt run --vehicle tcp:...` negotiates the pose streams the autopilot grants (40 Hz at
  SCHED_LOOP_RATE 50, not the 50 Hz it asks for, ODOMETRY not available) and tells the ground
  station the rate, without a request storm (through a relay that counts the COMMAND_LONGs).
- SimA and SimB driven on the SITL's skid-steer (`--clock vehicle`: one controller step per
  pose sample): every way-point reached, the final pose measured by the autopilot itself.
- Arming before the EKF is ready is refused with ArduPilot's words, and succeeds later.
- HOLD / MANUAL selected on the autopilot itself (its SERIAL1, as an RC switch would) stops
  the mission; AUTO from the station resumes it.
- The service SIGKILLed mid-mission: the rover stops after GUID_TIMEOUT plus braking.

The truth is read from the autopilot over a second link (`Watch`, SERIAL1), not from the
service. Each test has its own SITL (a fresh EKF, the rover at the origin): ~2 s to start.
Figures are printed (`pytest -s`) for the guide and the closing note.
"""

from __future__ import annotations

import math
import re
import select
import signal
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink import modes
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import GroundStation, Harness, ardupilot, start_service

pytestmark = pytest.mark.skipif(ardupilot.skip_reason() is not None,
                                reason=ardupilot.skip_reason() or "")
SPEEDUP = 10
VFO_WMAX_RADPS = 0.5  # the yaw-rate limit used on this autopilot (see Drive.prepare)
REST_MPS = 0.05  # at rest: the SITL's velocity estimate of a still rover stays below this


class CountingRelay:
    """One TCP client (the service) <-> the SITL; counts the commands the client sends."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.commands: Counter[tuple[int, int]] = Counter()  # (command, param1)
        self.param_reads: list[str] = []
        self.log: list[tuple[float, int, int, float]] = []
        self._parser = mav.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _count(self, data: bytes) -> None:
        for m in self._parser.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG":
                self.commands[(m.command, int(m.param1))] += 1
                self.log.append((round(time.monotonic(), 3), m.command, int(m.param1), m.param2))
            elif m.get_type() == "PARAM_REQUEST_READ":
                self.param_reads.append(m.param_id)

    def _run(self) -> None:
        self.server.settimeout(0.1)
        client = None
        while client is None and not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
        if client is None:
            return
        upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=5)
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([client, upstream], [], [], 0.1)
                for s in ready:
                    data = s.recv(65536)
                    if not data:
                        return
                    if s is client:
                        self._count(data)
                        upstream.sendall(data)
                    else:
                        client.sendall(data)
        except OSError:
            return  # one side went away (the service stopped first): the relay ends
        finally:
            client.close()
            upstream.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.server.close()

    def total(self) -> int:
        return sum(self.commands.values())


@pytest.fixture
def sitl() -> Iterator[ardupilot.Sitl]:
    with ardupilot.running(speedup=SPEEDUP) as s:
        yield s


def test_service_negotiates_the_rate_ardupilot_grants_without_a_storm(sitl, tmp_path):
    relay = CountingRelay(sitl.port)
    procs = Harness()
    gcs = None
    try:
        _, gcs_port = start_service(procs, relay.port, "--no-state")
        gcs = GroundStation(gcs_port)
        gcs.wait_heartbeat()
        hit = gcs.wait_text(r"Pose (\d+) Hz via (\S+)", timeout=30)
        assert hit is not None, f"no rate announced; texts: {gcs.statustexts[-10:]}"
        assert int(hit.group(1)) == 40 and hit.group(2) == "LPN+ATTITUDE"
        assert gcs.wait_text(r"SCHED_LOOP_RATE>=63 \(now 50\)", timeout=5)
        t_announced = time.monotonic()
        while time.monotonic() - t_announced < 10:  # 100 s of autopilot time
            gcs.recv(["HEARTBEAT"], timeout=0.5)
        smi = {p1: n for (cmd, p1), n in relay.commands.items()
               if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL}
        # 50 Hz and 40 Hz for each pose stream, ODOMETRY once, GLOBAL_POSITION_INT once
        assert smi[mav.MAVLINK_MSG_ID_ODOMETRY] == 1
        assert smi[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 2
        assert smi[mav.MAVLINK_MSG_ID_ATTITUDE] == 2
        # read once at most: the parameter merge's fetch of the whole list usually brings it
        # first (the announcement above says the value was learnt either way)
        assert relay.param_reads.count("SCHED_LOOP_RATE") <= 1
        assert relay.total() <= 12, relay.commands  # was 5 a second, forever
        assert not any(re.search("Odometry lost", t) for t in gcs.statustexts)
    finally:
        if gcs is not None:
            gcs.close()
        procs.close()
        relay.close()


# ---- driving the SITL ---------------------------------------------------------------------

class Watch:
    """A second link straight to the autopilot (SERIAL1, as a telemetry radio or an RC
    receiver's mode switch would be): its own pose, mode and parameters, read in a thread."""

    def __init__(self, sitl: ardupilot.Sitl) -> None:
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sitl.port + 2}",
                                               source_system=250, source_component=1)
        self.conn.wait_heartbeat(timeout=10)
        self.lock = threading.Lock()
        self.pose: list[tuple[int, float, float, float, float]] = []  # t_ms, x, y, yaw, speed
        self._yaw: dict[int, float] = {}
        self.mode: int | None = None
        self.armed = False
        self.params: dict[str, float] = {}
        self._stop = threading.Event()
        for msg_id in (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE):
            self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 25000)  # 40 Hz, this link
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def command(self, cmd: int, *p: float) -> None:
        q = [float(x) for x in p] + [0.0] * (7 - len(p))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *q)

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() != 1:
                continue
            t = m.get_type()
            with self.lock:
                if t == "ATTITUDE":
                    self._yaw[m.time_boot_ms] = m.yaw
                elif t == "LOCAL_POSITION_NED" and m.time_boot_ms in self._yaw:
                    self.pose.append((m.time_boot_ms, m.x, m.y, self._yaw.pop(m.time_boot_ms),
                                      math.hypot(m.vx, m.vy)))
                    if len(self._yaw) > 50:
                        self._yaw.clear()
                elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self.mode = int(m.custom_mode)
                    self.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                elif t == "PARAM_VALUE":
                    self.params[str(m.param_id)] = float(m.param_value)

    def last(self) -> tuple[int, float, float, float, float]:
        with self.lock:
            return self.pose[-1]

    def since(self, t_ms: int) -> list[tuple[int, float, float, float, float]]:
        with self.lock:
            return [p for p in self.pose if p[0] >= t_ms]

    def wait_sitl(self, seconds: float, speedup: float) -> None:
        """Let `seconds` of autopilot time pass (bounded in wall time)."""
        t0, deadline = self.last()[0], time.monotonic() + 5 * seconds / speedup + 5
        while self.last()[0] - t0 < seconds * 1000 and time.monotonic() < deadline:
            time.sleep(0.01)

    def param(self, name: str, timeout_s: float = 5.0, default: float | None = None) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                with self.lock:
                    if name in self.params:
                        return self.params[name]
                time.sleep(0.02)
        if default is not None:
            return default
        raise AssertionError(f"autopilot parameter {name} not read")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


class Drive:
    """A SITL, `vfo-rt run --clock vehicle` on it, a station on the service, and a Watch."""

    def __init__(self, sitl: ardupilot.Sitl, procs: Harness) -> None:
        self.sitl, self.procs = sitl, procs
        self.svc, gport = start_service(procs, sitl.port, "--no-state", "--clock", "vehicle")
        self.gcs = GroundStation(gport, harness=procs)
        self.gcs.wait_heartbeat()
        self.watch = Watch(sitl)
        self.reached: dict[int, tuple[int, float, float]] = {}  # seq -> pose when reported
        self.gcs.on_message = self._on_message
        self.items: list[Any] = []

    def _on_message(self, m: Any) -> None:
        if m.get_type() == "MISSION_ITEM_REACHED" and self.watch.pose:
            t_ms, x, y, _yaw, _v = self.watch.last()
            self.reached.setdefault(int(m.seq), (t_ms, x, y))

    def prepare(self, mission: str) -> dict[int, tuple[float, float]]:
        """VFO parameters for this autopilot, the mission uploaded; the way-points by seq."""
        g, w = self.gcs, self.watch
        assert g.wait_text(r"Pose 40 Hz via LPN\+ATTITUDE", 30), g.statustexts
        # VFO_WMAX well below ATC_STR_RAT_MAX: the autopilot's turn-rate loop lags (~0.3 s)
        # and decelerates the turn at ATC_STR_ACC_MAX, so the yaw overshoots a stop by about
        # w^2 / (2 ATC_STR_ACC_MAX) and the VFO loop rings at 2 rad/s (measured: the final
        # yaw error is 0.16-0.86 rad at 2, 0.08 at 1, 0.015 at 0.5 rad/s).
        str_rat_max_rad = math.radians(w.param("ATC_STR_RAT_MAX"))  # deg/s on the autopilot
        self.str_acc_max_rad = math.radians(w.param("ATC_STR_ACC_MAX"))
        wmax = min(VFO_WMAX_RADPS, str_rat_max_rad)
        assert g.set_param("VFO_WMAX", wmax).param_value == pytest.approx(wmax)
        self.items = read_mission_file(builtin_mission(mission))
        g.upload(self.items)
        return {it.seq: (it.x, it.y) for it in self.items[1:]
                if it.command == mav.MAV_CMD_NAV_WAYPOINT}

    def arm_when_ready(self, timeout_s: float = 60.0) -> list[int]:
        """Arm until the autopilot accepts; the final results of the attempts."""
        results: list[int] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            ack = self.gcs.arm()
            if ack is not None:
                results.append(int(ack.result))
                if ack.result == mav.MAV_RESULT_ACCEPTED:
                    return results
            time.sleep(0.1)
        raise AssertionError(f"never armed: {results}; {self.gcs.statustexts[-8:]}")

    def close(self) -> None:
        self.gcs.close()
        self.watch.close()


@pytest.fixture
def drive() -> Iterator[Drive]:
    with ardupilot.running(speedup=SPEEDUP) as sitl, Harness() as procs:
        d = Drive(sitl, procs)
        try:
            yield d
        finally:
            d.close()


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@pytest.mark.parametrize("mission", ["simA", "simB"])
def test_paper_mission_on_the_sitl_reaches_every_way_point_and_the_final_pose(drive, mission):
    d, g = drive, drive.gcs
    wps = d.prepare(mission)
    d.arm_when_ready()
    assert g.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
    t0_ms = d.watch.last()[0]
    done = g.wait_text(r"Mission complete: tau_N ([\d.]+) s", timeout=60)
    assert done, g.statustexts[-10:]
    t_done_ms = d.watch.last()[0]
    d.watch.wait_sitl(3.0, SPEEDUP)  # settled: the autopilot's own pose a few seconds later
    _t, x, y, yaw, speed = d.watch.last()
    assert sorted(d.reached) == sorted(wps), (d.reached, g.statustexts[-10:])
    dist = {seq: math.hypot(px - wps[seq][0], py - wps[seq][1])
            for seq, (_t, px, py) in d.reached.items()}
    last = max(wps)
    yaw_goal = math.radians(next(it.param4 for it in d.items if it.seq == last))
    pos_err, yaw_err = math.hypot(x - wps[last][0], y - wps[last][1]), abs(_wrap(yaw - yaw_goal))
    passes = {seq: round((t - t0_ms) / 1000, 2) for seq, (t, _x, _y) in sorted(d.reached.items())}
    print(f"\n{mission} on SITL: passes (SITL s from AUTO) {passes}; distance when reported "
          f"{ {k: round(v, 4) for k, v in dist.items()} }; tau_N {done.group(1)} s, mission "
          f"{(t_done_ms - t0_ms) / 1000:.2f} s; final error {pos_err:.4f} m, "
          f"{yaw_err:.4f} rad, speed {speed:.3f} m/s; ATC_STR_ACC_MAX "
          f"{d.str_acc_max_rad:.2f} rad/s/s, VFO_WMAX {VFO_WMAX_RADPS} rad/s")
    assert max(dist.values()) <= 0.05
    assert pos_err <= 0.05 and yaw_err <= 0.05
    assert not any("Odometry lost" in t for t in g.statustexts)


def test_arming_before_the_ekf_is_ready_is_refused_with_ardupilots_reason(drive):
    d, g = drive, drive.gcs
    assert g.wait_text(r"Pose 40 Hz", 30)
    results = d.arm_when_ready()
    t_armed = time.monotonic()
    refused = [r for r in results if r != mav.MAV_RESULT_ACCEPTED]
    assert mav.MAV_RESULT_FAILED in refused, results  # the autopilot's own answer, final
    assert g.in_progress >= 2  # each attempt that reached the autopilot: IN_PROGRESS first
    # its reasons, at its severity (CRITICAL), reached the station
    arm_texts = [(sev, t) for sev, t in g.severities if t.startswith("fw: Arm: ")]
    assert arm_texts and all(sev == mav.MAV_SEVERITY_CRITICAL for sev, _ in arm_texts)
    assert any(t.startswith("Arm: autopilot refused (FAILED)") for t in g.statustexts)
    # never shown armed before the autopilot was; armed after
    assert not any(armed for t, _m, armed in g.modes if t < t_armed - 0.5)
    g.expect(["HEARTBEAT"], 5, lambda m: m.get_srcComponent() == 1
             and m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, "armed heartbeat")
    assert d.watch.armed and d.watch.mode == modes.GUIDED
    print(f"\narm attempts: {len(results)} ({results}); reasons {sorted({t for _, t in arm_texts})}")


def _service_mode(g: GroundStation, mode: int, armed: bool, timeout_s: float = 5.0) -> Any:
    return g.expect(["HEARTBEAT"], timeout_s, lambda m: m.get_srcComponent() == 1
                    and m.custom_mode == mode
                    and bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED) == armed,
                    f"service heartbeat mode {mode} armed {armed}")


def test_a_mode_switch_on_the_autopilot_stops_the_mission_and_auto_resumes_it(drive):
    d, g, w = drive, drive.gcs, drive.watch
    d.prepare("simA")
    d.arm_when_ready()
    assert g.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
    for k, (mode, name) in enumerate(((modes.HOLD, "HOLD"), (modes.MANUAL, "MANUAL")), 1):
        deadline = time.monotonic() + 30
        while k not in d.reached and time.monotonic() < deadline:
            g.recv(["HEARTBEAT"], 0.2)
        assert k in d.reached, g.statustexts[-8:]
        g.idle(0.1)  # 1 s of autopilot time under way toward #k+1
        w.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        assert g.wait_text(rf"Autopilot in {name}: stopped, AUTO resumes", 5), g.statustexts[-8:]
        _service_mode(g, modes.HOLD, armed=False)  # neither AUTO nor armed: not in GUIDED
        w.wait_sitl(3.0, SPEEDUP)
        t_ms, x, y, _yaw, speed = w.last()
        assert w.mode == mode and speed < 0.05  # stopped, and left in the pilot's mode
        assert k + 1 not in d.reached
        assert g.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
        _service_mode(g, modes.AUTO, armed=True)
        assert w.mode == modes.GUIDED
    deadline = time.monotonic() + 30
    while 3 not in d.reached and time.monotonic() < deadline:  # moved on to the next one
        g.recv(["HEARTBEAT"], 0.2)
    assert 3 in d.reached, g.statustexts[-8:]
    assert any(t.startswith("AUTO: resuming toward #2") for t in g.statustexts)
    assert any(t.startswith("AUTO: resuming toward #3") for t in g.statustexts)


def test_the_service_killed_mid_mission_the_rover_stops_after_guid_timeout(drive):
    d, g, w = drive, drive.gcs, drive.watch
    d.prepare("simA")
    # Rover V4.7 has no GUID_TIMEOUT parameter: its guided-setpoint timeout is a fixed 3 s
    guid_timeout_s = w.param("GUID_TIMEOUT", 2.0, default=3.0)
    d.arm_when_ready()
    assert g.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
    deadline = time.monotonic() + 30
    while 1 not in d.reached and time.monotonic() < deadline:
        g.recv(["HEARTBEAT"], 0.2)
    assert 1 in d.reached
    w.wait_sitl(3.0, SPEEDUP)  # cruising toward #2
    t_kill, x0, y0, _yaw, v_kill = w.last()
    d.procs.stop(d.svc, signal.SIGKILL)
    w.wait_sitl(guid_timeout_s + 4.0, SPEEDUP)
    track = w.since(t_kill)
    # stopped: the first sample at rest (after it the estimate wanders at 1-4 cm/s)
    at_rest = [p for p in track if p[4] < REST_MPS]
    assert at_rest, track[-1]
    t_stop = at_rest[0][0]
    rolled = [p for p in track if p[0] <= t_stop]
    path_m = sum(math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in zip(rolled, rolled[1:]))
    rest = at_rest[0]
    braking_s = 1.0  # measured: ~0.5 m/s to rest in under 1 s (ATC_DECEL_MAX default)
    bound_m = max(v_kill, 0.1) * (guid_timeout_s + braking_s)
    print(f"\nkill at {v_kill:.3f} m/s: stopped {(t_stop - t_kill) / 1000:.2f} s later "
          f"(GUID_TIMEOUT {guid_timeout_s:g} s), rolled {path_m:.3f} m "
          f"({math.hypot(rest[1] - x0, rest[2] - y0):.3f} m straight), bound {bound_m:.3f} m")
    assert v_kill > 0.1  # it was driving
    assert (t_stop - t_kill) / 1000 <= guid_timeout_s + braking_s
    assert path_m <= bound_m
