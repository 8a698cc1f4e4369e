"""Helpers for end-to-end tests: real simulator and service processes on loopback, and a
pymavlink ground-station client. Every process started here is killed by `Processes.close()`."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from tools.procs import free_port, stop_processes

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Processes:
    procs: list[subprocess.Popen] = field(default_factory=list)

    def start(self, args: list[str], **kw) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, text=True,
                             stdout=subprocess.PIPE, stderr=kw.pop("stderr", subprocess.DEVNULL),
                             **kw)
        self.procs.append(p)
        return p

    def close(self) -> None:
        stop_processes(self.procs)


def start_sim(procs: Processes, *extra: str, port: int = 0) -> tuple[subprocess.Popen, int]:
    """Start vfo-sim on TCP `port` (0: a free one); returns (process, port) once it listens."""
    p = procs.start(["-m", "firmware_sim", "--tcp", f"127.0.0.1:{port}", "--quiet", *extra])
    return p, wait_listening(p, r"listening on tcp:127\.0\.0\.1:(\d+)")


def start_sim_serial(procs: Processes, device: str, *extra: str) -> subprocess.Popen:
    p = procs.start(["-m", "firmware_sim", "--serial", device, "--quiet", *extra])
    wait_listening(p, r"listening on serial:")
    return p


def wait_listening(p: subprocess.Popen, pattern: str) -> int:
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        m = re.search(pattern, line or "")
        if m:
            return int(m.group(1)) if m.groups() else 0
        if p.poll() is not None:
            break
    raise RuntimeError("vfo-sim did not start")


def start_service(procs: Processes, vehicle: int | str, *extra: str,
                  gcs_port: int | None = None) -> tuple[subprocess.Popen, int]:
    """`vehicle`: the simulator's TCP port, or a link URL (e.g. a serial device path)."""
    gcs_port = gcs_port or free_port()
    url = f"tcp:127.0.0.1:{vehicle}" if isinstance(vehicle, int) else vehicle
    p = procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", url,
                     "--gcs", f"udpin:127.0.0.1:{gcs_port}", *extra])
    return p, gcs_port


class Gcs:
    """A minimal ground station over pymavlink (sys 255, comp 190)."""

    def __init__(self, port: int, sysid: int = 255) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=190)
        self.statustexts: list[str] = []
        self.reached: list[int] = []
        self._hb = 0.0

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._hb >= 0.5:
            self._hb = now
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, types=None, timeout: float = 5.0, cond=None):
        """Next message of the given types (bookkeeping STATUSTEXT / ITEM_REACHED on the way)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.heartbeat()
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            t = m.get_type()
            if t == "STATUSTEXT":
                self.statustexts.append(m.text)
            elif t == "MISSION_ITEM_REACHED":
                self.reached.append(m.seq)
            if (types is None or t in types) and (cond is None or cond(m)):
                return m
        return None

    def wait_heartbeat(self, timeout: float = 15.0):
        m = self.recv(["HEARTBEAT"], timeout, cond=lambda m: m.get_srcSystem() == 1
                      and m.get_srcComponent() == 1)
        if m is None:
            raise TimeoutError("no heartbeat from the service")
        self.conn.target_system, self.conn.target_component = 1, 1
        return m

    def command(self, cmd: int, *params: float, timeout: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        return self.recv(["COMMAND_ACK"], timeout, cond=lambda m: m.command == cmd)

    def set_param(self, name: str, value: float, timeout: float = 5.0):
        self.conn.mav.param_set_send(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
        return self.recv(["PARAM_VALUE"], timeout,
                         cond=lambda m: m.param_id.rstrip("\x00") == name)

    def get_param(self, name: str, timeout: float = 5.0):
        self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        return self.recv(["PARAM_VALUE"], timeout,
                         cond=lambda m: m.param_id.rstrip("\x00") == name)

    def arm(self):
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def set_mode(self, mode: int):
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def wait_text(self, pattern: str, timeout: float) -> re.Match | None:
        rx = re.compile(pattern)
        for t in self.statustexts:
            if m := rx.search(t):
                return m
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.recv(["STATUSTEXT"], deadline - time.monotonic())
            if m is not None and (hit := rx.search(m.text)):
                return hit
        return None


def same_mission(a, b) -> bool:
    """Equal as the vehicle stores them (params travel as float32)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if (x.seq, x.frame, x.command) != (y.seq, y.frame, y.command):
            return False
        for f in ("param1", "param2", "param3", "param4", "x", "y", "z"):
            u, v = getattr(x, f), getattr(y, f)
            if not (math.isclose(u, v, rel_tol=1e-6, abs_tol=1e-6) or (math.isnan(u) and math.isnan(v))):
                return False
    return True
