"""The shared rig of the reliability scenarios: constants, the trial/scenario results, the
processes, a ground station, the simulator and UDP listeners, and the driving helpers.
"""

from __future__ import annotations

import math
import os
import select
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli.mission_client import (
    MissionTransferError,
    upload,
)
from vfo_rt.mavlink import modes
from vfo_rt.mission.items import MissionItem
from vfo_rt.testing import (
    GroundStation,
    Harness,
    accepted,
)

ROOT = Path(__file__).resolve().parents[2]
LO = "127.0.0.1"
START = "0,-4,3.5"  # SimA's initial pose (theta, north, east), as in the paper
SIMA_WAYPOINTS = [1, 2, 3, 4, 5]
SUCCESS, CLEAN, CORRUPT = "success", "clean failure", "corruption"
UNCONFIRMED = "unconfirmed"  # upload_loss: error reported, yet the new mission is in place
LOOP_STATS_MSG_ID = 253  # MAV_CMD_REQUEST_MESSAGE param1: loop statistics as STATUSTEXT


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ---- results --------------------------------------------------------------------------------
@dataclass
class Trial:
    outcome: str
    problems: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


class Checks:
    """Collects a trial's findings: `need` (liveness: a miss is a clean failure) and `safe`
    (integrity/safety: a miss is a corruption)."""

    def __init__(self) -> None:
        self.live: list[str] = []
        self.unsafe: list[str] = []
        self.info: dict[str, Any] = {}

    def need(self, ok: bool, what: str) -> bool:
        if not ok:
            self.live.append(what)
        return ok

    def safe(self, ok: bool, what: str) -> bool:
        if not ok:
            self.unsafe.append(what)
        return ok

    def trial(self) -> Trial:
        outcome = CORRUPT if self.unsafe else CLEAN if self.live else SUCCESS
        return Trial(outcome, [*self.unsafe, *self.live], self.info)


@dataclass
class ScenarioResult:
    name: str
    trials: list[Trial]
    seconds: float
    notes: list[str] = field(default_factory=list)

    def count(self, outcome: str) -> int:
        return sum(1 for t in self.trials if t.outcome == outcome)

    @property
    def successes(self) -> int:
        return self.count(SUCCESS)

    @property
    def clean_failures(self) -> int:
        return self.count(CLEAN)

    @property
    def corruptions(self) -> int:
        return self.count(CORRUPT)

    @property
    def problems(self) -> list[str]:
        return [f"trial {i}: {p}" for i, t in enumerate(self.trials) for p in t.problems]


# ---- processes ------------------------------------------------------------------------------
def trial_harness() -> Harness:
    """The processes of one trial (logs in a temp dir), run from the checkout."""
    return Harness(cwd=ROOT)


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (/proc/PID/stat)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[-1].split()  # after "(comm)", which may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ---- a ground station -----------------------------------------------------------------------
def trial_gcs(port: int, sysid: int = 255) -> GroundStation:
    """The trials' ground station: commands resent once after 3 s, parameters twice after 2 s."""
    return GroundStation(port, sysid, command_timeout_s=3.0, command_tries=2,
                         param_timeout_s=2.0, param_tries=3)


def _f32(v: float) -> float:
    return float(np.float32(v))


class SimMonitor:
    """A silent second TCP client of the simulator: records its own pose reports, so the
    vehicle's motion is seen even while the service's link is down. One thread, bounded."""

    def __init__(self, port: int, lifetime_s: float = 900.0) -> None:
        self.sock = socket.create_connection((LO, port), timeout=5.0)
        self.sock.setblocking(False)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        # (wall, sim t_ms, x, y, forward speed) per ODOMETRY; LOCAL_POSITION_NED sim times
        self.odom: deque[tuple[float, int, float, float, float]] = deque(maxlen=500_000)
        self.lpn_ms: deque[int] = deque(maxlen=10_000)
        self.gpi_ms: deque[int] = deque(maxlen=10_000)
        self.heartbeats: deque[tuple[float, int, bool]] = deque(maxlen=10_000)
        self._stop = threading.Event()
        self._end = time.monotonic() + lifetime_s
        self._thread = threading.Thread(target=self._run, name="SimMonitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set() and time.monotonic() < self._end:
            try:
                r, _, _ = select.select([self.sock], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not r:
                continue
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                return
            if not data:
                return
            now = time.monotonic()
            for m in self.parser.parse_buffer(data) or []:
                t = m.get_type()
                if t == "ODOMETRY":
                    self.odom.append((now, m.time_usec // 1000, m.x, m.y, m.vx))
                elif t == "LOCAL_POSITION_NED":
                    self.lpn_ms.append(m.time_boot_ms)
                elif t == "GLOBAL_POSITION_INT":
                    self.gpi_ms.append(m.time_boot_ms)
                elif t == "HEARTBEAT":
                    self.heartbeats.append(
                        (
                            now,
                            int(m.custom_mode),
                            bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
                        )
                    )

    def latest(self) -> tuple[float, int, float, float, float] | None:
        return self.odom[-1] if self.odom else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


class UdpListener:
    """A ground-station port that only listens (the service sends to it with udpout:)."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LO, port))
        self.port = self.sock.getsockname()[1]
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True

    def recv(self, timeout: float) -> list[tuple[float, Any]]:
        """Messages that arrive within `timeout` (returns as soon as one datagram came)."""
        r, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        if not r:
            return []
        data = self.sock.recv(65536)
        now = time.monotonic()
        return [(now, m) for m in self.parser.parse_buffer(data) or []]

    def close(self) -> None:
        self.sock.close()



# ---- driving helpers ------------------------------------------------------------------------
def _prepare_drive(
    gcs: GroundStation, items: Sequence[MissionItem], checks: Checks, params: dict[str, float] | None = None
) -> bool:
    for name, value in {"VFO_PROFILE": 1, **(params or {})}.items():
        m = gcs.set_param(name, value)
        if not checks.need(
            m is not None and _f32(m.param_value) == _f32(value),
            f"PARAM_SET {name}={value} not confirmed",
        ):
            return False
    try:
        upload(gcs.conn, items)
    except MissionTransferError as exc:
        checks.need(False, f"upload failed: {exc}")
        return False
    # the service needs odometry before it arms
    if not checks.need(gcs.position(10.0) is not None, "no LOCAL_POSITION_NED from the service"):
        return False
    return True


def _start_auto(gcs: GroundStation, checks: Checks) -> bool:
    return checks.need(accepted(gcs.arm()), "arm refused or not acknowledged") and checks.need(
        accepted(gcs.set_mode(modes.AUTO)), "AUTO refused or not acknowledged"
    )


def _wait_reached(gcs: GroundStation, seq: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while seq not in gcs.reached and time.monotonic() < deadline:
        gcs.recv(["MISSION_ITEM_REACHED"], deadline - time.monotonic())
    return seq in gcs.reached


def _check_completion(
    gcs: GroundStation,
    checks: Checks,
    timeout: float,
    since: float = -math.inf,
    expect: Sequence[int] = SIMA_WAYPOINTS,
) -> bool:
    done = gcs.wait_text(r"Mission complete", timeout, since)
    checks.need(done, f"no 'Mission complete' within {timeout:g} s")
    got = [s for s in gcs.reached if s in expect]
    checks.need(
        _in_order(got, expect),
        f"MISSION_ITEM_REACHED {gcs.reached}, want {list(expect)}",
    )
    return done


def _in_order(got: Sequence[int], expect: Sequence[int]) -> bool:
    """`expect` appears in `got` as a subsequence (a resumed mission may repeat some)."""
    it = iter(got)
    return all(any(g == e for g in it) for e in expect)


def _run_trials(jobs: Sequence[Callable[[], Trial]], parallel: bool) -> list[Trial]:
    """Run independent trials one after the other, or each in its own thread (each has its
    own processes and ports; every wait inside is bounded)."""
    if not parallel:
        return [job() for job in jobs]
    results: list[Trial | None] = [None] * len(jobs)

    def one(k: int) -> None:
        try:
            results[k] = jobs[k]()
        except Exception as exc:  # noqa: BLE001 - becomes the trial's finding
            results[k] = Trial(CLEAN, [f"trial crashed: {exc!r}"])

    threads = [threading.Thread(target=one, args=(k,), daemon=True) for k in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600.0)
    return [r if r is not None else Trial(CLEAN, ["trial did not finish"]) for r in results]


