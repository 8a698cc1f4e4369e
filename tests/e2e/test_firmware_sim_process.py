"""The real `vfo-sim` process over TCP, UDP and a pty, driven by a small pymavlink client.

Every process is ended and every socket / fd closed at teardown, even on failure; an autouse
fixture checks that this test process holds no more fds afterwards than before.
"""

from __future__ import annotations

import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

SIM = [sys.executable, "-m", "firmware_sim", "--quiet"]
ACCEPTED = mav.MAV_RESULT_ACCEPTED
GUIDED, HOLD = 15, 4
CUSTOM = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class _Writer:
    def __init__(self, write: Callable[[bytes], None]) -> None:
        self.write = write


class Client:
    """A GCS-side MAVLink endpoint over any byte pipe: write(bytes), read(timeout) -> bytes."""

    def __init__(self, write: Callable[[bytes], None], read: Callable[[float], bytes | None]):
        self._read = read
        self._enc = mav.MAVLink(_Writer(write), srcSystem=255, srcComponent=190)
        self._parser = mav.MAVLink(None)
        self._pending: list = []
        self.closed = False

    def send(self, msg) -> None:
        try:
            self._enc.send(msg)
        except OSError:  # the sim may just have exited (end of --duration)
            self.closed = True

    def recv(self, timeout: float) -> list:
        if self._pending:
            out, self._pending = self._pending, []
            return out
        data = self._read(timeout)
        if data is None:
            self.closed = True
            return []
        return [m for m in self._parser.parse_buffer(data) or () if m.get_type() != "BAD_DATA"]

    def wait_for(self, name: str, pred=lambda m: True, timeout: float = 5.0):
        """First message of that type matching pred; None on EOF; fails on timeout."""
        deadline = time.monotonic() + timeout
        while not self.closed:
            left = deadline - time.monotonic()
            assert left > 0, f"no {name} within {timeout} s"
            msgs = self.recv(min(left, 0.5))
            for i, m in enumerate(msgs):
                if m.get_type() == name and pred(m):
                    self._pending = msgs[i + 1 :] + self._pending
                    return m
        return None

    def command(self, command: int, p1: float = 0.0, p2: float = 0.0) -> int:
        self.send(mav.MAVLink_command_long_message(1, 1, command, 0, p1, p2, 0, 0, 0, 0, 0))
        ack = self.wait_for("COMMAND_ACK", lambda m: m.command == command)
        return ack.result

    def setpoint(self, vx: float, yaw_rate: float, t_ms: int = 0) -> None:
        self.send(
            mav.MAVLink_set_position_target_local_ned_message(
                t_ms, 1, 1, mav.MAV_FRAME_BODY_NED, 0x05E7, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yaw_rate
            )
        )

    def arm_guided(self) -> None:
        assert self.command(400, 1) == ACCEPTED
        assert self.command(176, CUSTOM, GUIDED) == ACCEPTED


def _readable(fd: int, timeout: float) -> bool:
    return bool(select.select([fd], [], [], max(0.0, timeout))[0])


def tcp_client(sock: socket.socket) -> Client:
    def read(timeout: float) -> bytes | None:
        if not _readable(sock.fileno(), timeout):
            return b""
        try:
            return sock.recv(65536) or None
        except ConnectionError:
            return None

    return Client(sock.sendall, read)


def fd_client(fd: int) -> Client:
    def read(timeout: float) -> bytes | None:
        return os.read(fd, 65536) if _readable(fd, timeout) else b""

    def write(data: bytes) -> None:
        os.write(fd, data)

    return Client(write, read)


def yaw_of(odo) -> float:
    return 2.0 * math.atan2(odo.q[3], odo.q[0])


class Sim:
    def __init__(self, proc: subprocess.Popen, links: dict[str, str]) -> None:
        self.proc, self.links = proc, links

    def tcp_addr(self) -> tuple[str, int]:
        host, port = self.links["tcp"].rsplit(":", 1)
        return host, int(port)


def _ready_lines(proc: subprocess.Popen, n: int, timeout: float) -> list[str]:
    fd, buf = proc.stdout.fileno(), b""
    deadline = time.monotonic() + timeout
    while buf.count(b"\n") < n:
        left = deadline - time.monotonic()
        assert left > 0 and proc.poll() is None, f"sim not ready: {buf!r}"
        if _readable(fd, min(left, 0.2)):
            buf += os.read(fd, 4096)
    return buf.decode().splitlines()


@pytest.fixture(autouse=True)
def no_leaked_fds():
    before = set(os.listdir("/proc/self/fd"))
    yield
    leaked = set(os.listdir("/proc/self/fd")) - before
    assert not leaked, f"fds left open: {leaked}"


@pytest.fixture
def spawn(tmp_path):
    procs: list[subprocess.Popen] = []

    def start(*args: str, links: int = 1) -> Sim:
        with open(tmp_path / f"sim{len(procs)}.stderr", "wb") as err:
            proc = subprocess.Popen([*SIM, *args], stdout=subprocess.PIPE, stderr=err)
        procs.append(proc)
        found = {}
        for line in _ready_lines(proc, links, 15.0):
            kind, _, addr = line.rsplit(" ", 1)[-1].partition(":")
            found[kind] = addr
        return Sim(proc, found)

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(3.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            proc.stdout.close()


@pytest.fixture
def connect():
    socks: list[socket.socket] = []

    def open_tcp(sim: Sim) -> Client:
        sock = socket.create_connection(sim.tcp_addr(), timeout=5.0)
        socks.append(sock)
        return tcp_client(sock)

    def close_all() -> None:
        while socks:
            socks.pop().close()

    open_tcp.close_all = close_all
    try:
        yield open_tcp
    finally:
        close_all()


def drive(c: Client, vx: float, w: float, sim_s: float, every: int = 10) -> list:
    """Send (vx, w) now and on every `every`-th ODOMETRY; return the ODOMETRY seen for sim_s."""
    c.setpoint(vx, w)
    first = c.wait_for("ODOMETRY")
    seen = [first]
    while seen[-1].time_usec - first.time_usec < sim_s * 1e6:
        seen.append(c.wait_for("ODOMETRY"))
        if len(seen) % every == 0:
            c.setpoint(vx, w)
    return seen


def test_tcp_circle_of_radius_v_over_w_and_backward(spawn, connect):
    sim = spawn("--tcp", "127.0.0.1:0", "--speedup", "20")
    c = connect(sim)
    hb = c.wait_for("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.custom_mode == HOLD
    c.arm_guided()
    v, w = 1.0, 0.5
    odo = drive(c, v, w, sim_s=8.0)
    r = v / w  # start pose (0, 0, 0), turning right: centre at north 0, east r
    assert all(math.hypot(o.x, o.y - r) == pytest.approx(r, abs=1e-3) for o in odo)
    moving = [o for o in odo if o.vx == pytest.approx(v)]
    assert len(moving) > 0.8 * len(odo)
    swept = sum(math.remainder(yaw_of(b) - yaw_of(a), 2 * math.pi) for a, b in zip(odo, odo[1:]))
    assert swept > 3.5  # about 4 rad in 8 s
    assert all(o.time_usec % 1000 == 0 for o in odo)

    back = [o for o in drive(c, -1.0, 0.0, sim_s=2.0) if o.vx == -1.0]
    assert len(back) > 20
    for a, b in zip(back, back[1:]):
        dt = (b.time_usec - a.time_usec) / 1e6
        along = (b.x - a.x) * math.cos(yaw_of(a)) + (b.y - a.y) * math.sin(yaw_of(a))
        assert along == pytest.approx(-dt, abs=1e-3)


def test_setpoints_ignored_disarmed_or_hold_then_guided_timeout(spawn, connect):
    sim = spawn("--tcp", "127.0.0.1:0", "--speedup", "20", "--guided-timeout", "1")
    c = connect(sim)

    def still(sim_s: float) -> bool:
        return all((o.x, o.y, o.vx) == (0.0, 0.0, 0.0) for o in drive(c, 1.0, 0.3, sim_s, 5))

    assert still(1.0)  # disarmed, HOLD
    assert c.command(176, CUSTOM, GUIDED) == ACCEPTED
    assert still(1.0)  # disarmed, GUIDED
    assert c.command(400, 1) == ACCEPTED
    assert c.command(176, CUSTOM, HOLD) == ACCEPTED
    assert still(1.0)  # armed, HOLD
    assert c.command(176, CUSTOM, GUIDED) == ACCEPTED

    c.setpoint(1.0, 0.0)  # one setpoint, then silence
    text = c.wait_for("STATUSTEXT", lambda m: "timeout" in m.text, timeout=5.0)
    assert text is not None
    t0 = c.wait_for("ODOMETRY").time_usec
    odo = c.wait_for("ODOMETRY", lambda m: m.time_usec >= t0 + 1_000_000)
    assert odo.vx == 0.0 and 0.98 < odo.x < 1.1 and odo.y == 0.0  # ~1 s at 1 m/s, then stop
    assert sim.proc.poll() is None


def _lockstep_run(spawn, connect, log) -> tuple[bytes, list]:
    sim = spawn(
        "--tcp", "127.0.0.1:0", "--lockstep", "--lockstep-timeout", "5", "--duration", "2",
        "--plant", "diffdrive", "--track-width", "0.5", "--wheel-radius", "0.1",
        "--wheel-max", "10", "--wheel-tau", "0.1", "--accel-max", "50",
        "--noise-pos", "0.01", "--noise-yaw", "0.01", "--seed", "7",
        "--log-trajectory", str(log),
    )  # fmt: skip
    c = connect(sim)
    odo = c.wait_for("ODOMETRY")  # the awaited sample, re-sent on connect
    c.command(511, mav.MAVLINK_MSG_ID_ODOMETRY, 10_000)  # 100 Hz: 10 ms steps
    c.arm_guided()
    seen = []
    while odo is not None:
        seen.append((odo.time_usec, odo.x, odo.y, tuple(odo.q), odo.vx, odo.yawspeed))
        # Closed loop on the noisy odometry, so the noise stream matters to the trajectory.
        w = max(-3.0, min(3.0, 4.0 * math.remainder(1.0 - yaw_of(odo), 2 * math.pi)))
        c.setpoint(2.0, w, t_ms=odo.time_usec // 1000)
        odo = c.wait_for("ODOMETRY", timeout=10.0)
    assert sim.proc.wait(10.0) == 0
    return log.read_bytes(), seen


def test_lockstep_bit_identical_and_diffdrive_wheel_limits(spawn, connect, tmp_path):
    log1, odo1 = _lockstep_run(spawn, connect, tmp_path / "a.csv")
    log2, odo2 = _lockstep_run(spawn, connect, tmp_path / "b.csv")
    assert log1 == log2 and odo1 == odo2

    assert [o[0] for o in odo1] == [10_000 * k for k in range(201)]  # every sample answered
    rows = [tuple(map(float, r.split(","))) for r in log1.decode().splitlines()[1:]]
    assert len(rows) == 201 and rows[1][0] == 0.01 and rows[-1][0] == 2.0
    wheels = [((u2 + u1 * 0.25) / 0.1, (u2 - u1 * 0.25) / 0.1) for *_, u1, u2 in rows]
    assert max(abs(s) for pair in wheels for s in pair) <= 10.0 + 1e-9
    assert max(max(pair) for pair in wheels) > 9.9  # 2 m/s asked for, 1 m/s possible
    for a, b in zip(wheels, wheels[1:]):
        assert abs(b[0] - a[0]) <= 0.5 + 1e-9 and abs(b[1] - a[1]) <= 0.5 + 1e-9
    assert rows[-1][5] <= 1.0 + 1e-12 and rows[-1][3] != 0.0  # it turned toward yaw 1 rad
    assert any(o[1] != r[2] for o, r in zip(odo1[1:], rows))  # odometry was noisy


def test_serial_over_a_pty(spawn):
    master, slave = os.openpty()
    try:
        sim = spawn("--serial", os.ttyname(slave), "--speedup", "10")
        assert sim.links["serial"] == os.ttyname(slave)
        c = fd_client(master)
        assert c.wait_for("HEARTBEAT").get_srcSystem() == 1
        c.arm_guided()
        c.setpoint(1.0, 0.0)
        assert c.wait_for("ODOMETRY", lambda m: m.x > 0.5).vx == pytest.approx(1.0)
    finally:
        os.close(master)
        os.close(slave)


def test_udp_replies_to_the_last_sender(spawn):
    sim = spawn("--udp", "127.0.0.1:0", "--speedup", "5")
    host, port = sim.links["udp"].rsplit(":", 1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.connect((host, int(port)))

        def read(timeout: float) -> bytes:
            return sock.recv(65536) if _readable(sock.fileno(), timeout) else b""

        c = Client(sock.send, read)
        assert c.command(512, mav.MAVLINK_MSG_ID_HOME_POSITION) == ACCEPTED
        home = c.wait_for("HOME_POSITION")
        assert (home.latitude, home.longitude) == (-353632610, 1491652300)
        assert c.command(12345) == mav.MAV_RESULT_UNSUPPORTED
        assert c.wait_for("ODOMETRY") is not None


def test_next_client_after_a_disconnect_then_sigterm_closes_cleanly(spawn, connect):
    sim = spawn("--tcp", "127.0.0.1:0", "--speedup", "5")
    first = connect(sim)
    assert first.wait_for("HEARTBEAT") is not None
    connect.close_all()
    c = connect(sim)
    assert c.command(512, mav.MAVLINK_MSG_ID_HEARTBEAT) == ACCEPTED
    sim.proc.send_signal(signal.SIGTERM)
    assert sim.proc.wait(5.0) == 0
    while c.recv(1.0):  # drain, then the server side must have closed the socket
        pass
    assert c.closed


def test_duration_lockstep_without_controller_and_entry_points(spawn, tmp_path):
    log = tmp_path / "t.csv"
    sim = spawn(
        "--tcp", "127.0.0.1:0", "--lockstep", "--lockstep-timeout", "0.01", "--duration", "0.5",
        "--mode", "GUIDED", "--log-trajectory", str(log),
    )  # fmt: skip
    assert sim.proc.wait(10.0) == 0  # nobody answers: it still advances, 20 ms per timeout
    rows = log.read_text().splitlines()
    assert rows[0] == "t,theta,x,y,u1,u2" and len(rows) == 2 + 25 and rows[-1].startswith("0.5,")
    exe = shutil.which("vfo-sim")
    cmd = [exe] if exe else [sys.executable, "-m", "firmware_sim"]
    out = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0 and "--lockstep-timeout" in out.stdout
