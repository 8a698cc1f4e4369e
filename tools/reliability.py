"""Reliability scenarios for the vfo-rt service, end to end over loopback.

Each scenario starts the real simulator and service processes, injects one kind of fault and
sorts every trial into: success (every property held), clean failure (something did not get
done, but nothing was left wrong: e.g. an upload refused with the old mission intact) or
corruption (a state that must never happen: a mixed mission, a vehicle that kept driving,
parameters lost after a restart, a second ground station's upload taken mid-transfer).

    python -m tools.reliability [--trials N] [--only NAME,..] [--soak-ticks N]

prints one table. The scenario functions take small sizes for tests/e2e/test_reliability.py.
Every wait is bounded, every process, socket and thread is closed on the way out.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import random
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from tools.fault_relay import TcpRelay, UdpRelay
from vfo_rt.cli.mission_client import (
    ITEM_TIMEOUT_S,
    MissionTransferError,
    connect,
    download,
    upload,
)
from vfo_rt.mavlink import modes
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import MissionItem
from vfo_rt.testing import (
    GroundStation,
    Harness,
    accepted,
    free_port,
    same_mission,
    start_service,
    start_sim,
)

ROOT = Path(__file__).resolve().parents[1]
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


# ---- missions -------------------------------------------------------------------------------
def sima() -> list[MissionItem]:
    return read_mission_file(builtin_mission("simA"))


def _on_grid(v: float) -> float:
    # Local-frame x/y travel as int32 metres * 1e4 in MISSION_ITEM_INT.
    return round(v * 1e4) / 1e4


def random_mission(rng: random.Random, n_items: int) -> list[MissionItem]:
    """A valid mission of n_items rows (home + way-points, some speed/reverse changes)."""
    if n_items < 2:
        raise ValueError("a mission needs home and one way-point")
    frame = mav.MAV_FRAME_LOCAL_NED
    home = MissionItem(0, frame, mav.MAV_CMD_NAV_WAYPOINT, x=-4.0, y=3.5)
    rows = [home]
    x, y = _on_grid(rng.uniform(-10, 10)), _on_grid(rng.uniform(-10, 10))
    heading = rng.uniform(-math.pi, math.pi)
    while len(rows) < n_items:
        seq = len(rows)
        last = seq == n_items - 1
        r = rng.random()
        if not last and r < 0.08:
            speed = round(rng.uniform(0.2, 1.0), 3)
            rows.append(
                MissionItem(
                    seq,
                    mav.MAV_FRAME_MISSION,
                    mav.MAV_CMD_DO_CHANGE_SPEED,
                    param1=1.0,
                    param2=speed,
                    param3=-1.0,
                )
            )
            continue
        if not last and r < 0.12:
            rows.append(
                MissionItem(
                    seq,
                    mav.MAV_FRAME_MISSION,
                    mav.MAV_CMD_DO_SET_REVERSE,
                    param1=float(rng.randint(0, 1)),
                )
            )
            continue
        heading += rng.uniform(-2.0, 2.0)
        step = rng.uniform(0.5, 4.0)
        x, y = _on_grid(x + step * math.cos(heading)), _on_grid(y + step * math.sin(heading))
        radius = 0.0 if rng.random() < 0.3 else round(rng.uniform(0.005, 0.5), 4)
        yaw = (
            (math.nan if rng.random() < 0.3 else round(rng.uniform(-180, 180), 3)) if last else 0.0
        )
        rows.append(
            MissionItem(seq, frame, mav.MAV_CMD_NAV_WAYPOINT, param2=radius, param4=yaw, x=x, y=y)
        )
    return rows


def shifted_sima(rng: random.Random) -> list[MissionItem]:
    dx, dy = _on_grid(rng.uniform(-5, 5)), _on_grid(rng.uniform(-5, 5))
    return [replace(it, x=_on_grid(it.x + dx), y=_on_grid(it.y + dy)) for it in sima()]


def _download(conn: Any, tries: int = 3) -> list[MissionItem] | None:
    for _ in range(tries):
        try:
            return download(conn)
        except MissionTransferError:
            continue
    return None


# ---- scenario 1: upload_loss ----------------------------------------------------------------
def upload_loss(
    trials: int = 100,
    *,
    loss: float = 0.2,
    min_items: int = 5,
    max_items: int = 50,
    seed: int = 1,
    client_timeout_s: float = ITEM_TIMEOUT_S,
) -> ScenarioResult:
    """Mission uploads through a UdpRelay losing `loss` of the datagrams each way; after each
    one, what the service holds is downloaded directly (no relay) and compared. The client
    waits client_timeout_s for each reply (the protocol default 1.5 s unless told)."""
    t0 = time.monotonic()
    rng = random.Random(seed)
    out: list[Trial] = []
    notes: list[str] = []
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--start", START)
        _svc, gport = start_service(rig, port, "--no-state")
        relay = UdpRelay(0, (LO, gport), seed=seed, drop=loss).start()
        rig.stack.callback(relay.stop)
        lossy = connect(f"udpout:{LO}:{relay.port}", source_system=255, source_component=190)
        rig.stack.callback(lossy.close)
        check = trial_gcs(gport, sysid=250)
        rig.stack.callback(check.close)
        check.wait_service()
        previous = sima()
        upload(check.conn, previous)  # a known mission to start from
        held = _download(check.conn)
        if held is None or not same_mission(held, previous):
            raise RuntimeError("could not set up the initial mission")
        unconfirmed = 0
        durations = []
        for i in range(trials):
            small = i % 2 == 0  # alternate small and large missions
            lo, hi = (
                (min_items, max(min_items, (min_items + max_items) // 3))
                if small
                else (min((min_items + max_items) // 2, max_items), max_items)
            )
            if i % 4 == 1:
                items = shifted_sima(rng)
            else:
                items = random_mission(rng, rng.randint(lo, hi))
            ts = time.monotonic()
            error: MissionTransferError | None = None
            try:
                upload(lossy, items, timeout_s=client_timeout_s)
            except MissionTransferError as exc:
                error = exc
            durations.append(time.monotonic() - ts)
            held = _download(check.conn)
            info = {
                "items": len(items),
                "seconds": round(durations[-1], 2),
                "error": None if error is None else str(error),
            }
            if held is None:  # cannot judge the trial; a lossless download should not fail
                out.append(Trial(CLEAN, ["direct download (no loss) failed"], info))
                continue
            if error is None and same_mission(held, items):
                out.append(Trial(SUCCESS, [], info))
                previous = items
            elif error is not None and same_mission(held, previous):
                out.append(Trial(CLEAN, [f"upload failed cleanly: {error}"], info))
            elif error is not None and same_mission(held, items):
                # The vehicle took it and every copy of its final ACK was lost: consistent,
                # only the ground station does not know (a download tells it).
                unconfirmed += 1
                out.append(Trial(UNCONFIRMED, [f"final ACK lost: {error}"], info))
                previous = items
            else:
                why = (
                    "accepted but holds a different mission"
                    if error is None
                    else (f"failed ({error}) and holds neither the old nor the new mission")
                )
                out.append(Trial(CORRUPT, [why], info))
                previous = held
            if error is not None:
                time.sleep(0.3)  # let the service's side of a broken transfer time out
        c2t, t2c = relay.to_target, relay.to_client
        notes.append(f"lost {c2t.dropped}/{c2t.received} up, {t2c.dropped}/{t2c.received} down")
        if durations:
            notes.append(f"upload mean {sum(durations) / len(durations):.1f} s")
        if unconfirmed:
            notes.append(f"{unconfirmed} unconfirmed (final ACK lost, new mission held)")
    return ScenarioResult("upload_loss", out, time.monotonic() - t0, notes)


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


# ---- scenario 2: odom_faults ----------------------------------------------------------------
ODOM_FAULTS: dict[str, tuple[str, ...]] = {
    "drop 10%": ("--odom-drop", "0.1"),
    "delay 20 ms": ("--odom-delay", "1"),
}


def _drive_sima(sim_args: Sequence[str], svc_args: Sequence[str] = ()) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--speedup", "5", "--start", START, *sim_args)
        svc, gport = start_service(rig, port, "--clock", "vehicle", "--no-state", *svc_args)
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if _prepare_drive(gcs, sima(), checks) and _start_auto(gcs, checks):
            t = time.monotonic()
            _check_completion(gcs, checks, 60.0)
            checks.info["wall_s"] = round(time.monotonic() - t, 2)
            m = gcs.position()
            if m is not None:
                checks.info["final_error_m"] = round(math.hypot(m.x - 1.5, m.y - 1.5), 4)
            lost = [t for _, t in gcs.texts if "Odometry lost" in t]
            checks.info["odometry_lost_texts"] = len(lost)
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc)
    return checks.trial()


def odom_faults(trials: int = 1, *, seed: int = 1, parallel: bool = False) -> ScenarioResult:
    """SimA at --speedup 5 (service --clock vehicle, decel profile) with 10 % of the odometry
    samples dropped, and separately with odometry one sample (20 ms) late."""
    t0 = time.monotonic()
    jobs: list[Callable[[], Trial]] = []
    names: list[str] = []
    for k in range(trials):
        for name, args in ODOM_FAULTS.items():
            extra = (*args, "--seed", str(seed + k)) if "drop" in name else args
            jobs.append(lambda extra=extra: _drive_sima(extra))
            names.append(name)
    out = _run_trials(jobs, parallel)
    notes = []
    for name, tr in zip(names, out):
        tr.info["fault"] = name
        log(f"odom_faults {name}: {tr.outcome} {tr.problems} {tr.info}")
    for name in ODOM_FAULTS:
        errs = [t.info.get("final_error_m") for t in out if t.info.get("fault") == name]
        notes.append(f"{name}: final err {errs} m")
    return ScenarioResult("odom_faults", out, time.monotonic() - t0, notes)


# ---- scenario 3: vehicle_cut ----------------------------------------------------------------
def vehicle_cut(
    trials: int = 1,
    *,
    cut_s: float = 2.0,
    speedup: float = 5.0,
    guided_timeout_s: float = 3.0,
    resume_s: float = 12.0,
    diagnose: bool = True,
) -> ScenarioResult:
    """The service <-> simulator TCP link cut for cut_s (wall) in the middle of SimA: the
    rover must stop within the firmware's guided timeout, the service must say so, and the
    mission must resume by itself within resume_s of the link's return. With `diagnose`, a
    mission that did not resume is re-armed and set to AUTO once more, to see if that helps."""
    t0 = time.monotonic()
    out = [
        _vehicle_cut_trial(cut_s, speedup, guided_timeout_s, resume_s, diagnose)
        for _ in range(trials)
    ]
    for tr in out:
        log(f"vehicle_cut: {tr.outcome} {tr.problems} {tr.info}")
    notes = [
        f"moved {[t.info.get('moved_for_sim_s') for t in out]} s (sim) into the cut",
        f"resumed by itself {[t.info.get('resumed_by_itself') for t in out]}",
    ]
    if any("completes_after_rearm" in t.info for t in out):
        notes.append(f"after re-arm {[t.info.get('completes_after_rearm') for t in out]}")
    return ScenarioResult("vehicle_cut", out, time.monotonic() - t0, notes)


def _vehicle_cut_trial(
    cut_s: float, speedup: float, guided_timeout_s: float, resume_s: float, diagnose: bool
) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        _sim, port = start_sim(
            rig,
            "--speedup",
            f"{speedup:g}",
            "--start",
            START,
            "--guided-timeout",
            f"{guided_timeout_s:g}",
        )
        relay = TcpRelay(0, (LO, port), seed=0).start()
        rig.stack.callback(relay.stop)
        monitor = SimMonitor(port)
        rig.stack.callback(monitor.close)
        svc, gport = start_service(rig, relay.port, "--clock", "vehicle", "--no-state")
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if not (_prepare_drive(gcs, sima(), checks) and _start_auto(gcs, checks)):
            return checks.trial()
        if not checks.need(_wait_reached(gcs, 1, 30.0), "way-point 1 never reached"):
            return checks.trial()
        gcs.idle(0.3)  # well into segment 2, at cruise speed
        before = monitor.latest()
        t_cut = time.monotonic()
        relay.cut(cut_s)
        gcs.idle(cut_s - (time.monotonic() - t_cut))
        t_back = t_cut + cut_s
        lost = gcs.text_seen(r"Odometry lost", t_cut)
        checks.need(lost is not None, "no 'Odometry lost' STATUSTEXT during the cut")
        if lost is not None:
            checks.info["lost_after_s"] = round(lost[0] - t_cut, 3)
        samples = [s for s in monitor.odom if t_cut <= s[0] < t_back]
        if checks.need(before is not None and len(samples) > 10, "no simulator pose samples"):
            assert before is not None
            t_sim0 = before[1]
            checks.info["speed_at_cut"] = round(before[4], 3)
            checks.need(abs(before[4]) > 0.05, "vehicle was not moving when the link was cut")
            moving = [s for s in samples if abs(s[4]) > 1e-9]
            last_move_ms = (moving[-1][1] - t_sim0) if moving else 0
            checks.info["moved_for_sim_s"] = round(last_move_ms / 1000, 3)
            limit_ms = (guided_timeout_s + 0.5) * 1000
            checks.safe(
                last_move_ms <= limit_ms,
                f"kept driving {last_move_ms / 1000:.2f} s (sim) after the cut, "
                f"guided timeout {guided_timeout_s:g} s",
            )
            end = samples[-1]
            moved = math.hypot(end[2] - before[2], end[3] - before[3])
            checks.info["moved_during_cut_m"] = round(moved, 3)
            checks.need(end[1] - t_sim0 > limit_ms, "cut too short to see the firmware stop")
        since = time.monotonic()
        checks.need(
            gcs.wait_text(r"Odometry back", 10.0, t_cut),
            "no 'Odometry back' after the link returned",
        )
        resumed = _check_completion(gcs, checks, resume_s, since)
        checks.info["resumed_by_itself"] = resumed
        if not resumed:
            # Diagnosis for the report: what state was it left in, does a re-arm help?
            hb = gcs.modes[-1] if gcs.modes else None
            checks.info["left_in"] = None if hb is None else {"mode": hb[1], "armed": hb[2]}
            later = time.monotonic()
            if diagnose and accepted(gcs.arm()) and accepted(gcs.set_mode(modes.AUTO)):
                checks.info["completes_after_rearm"] = bool(gcs.wait_text(
                    r"Mission complete", resume_s, later
                ))
        checks.info["relay"] = {
            "accepted": relay.counters.accepted,
            "refused": relay.counters.refused,
        }
        if checks.live or checks.unsafe:
            checks.info["texts"] = [t for _, t in gcs.texts][-12:]
            checks.info["service_log"] = rig.tail(svc)
    return checks.trial()


# ---- scenario 4: gcs_lost -------------------------------------------------------------------
def gcs_lost(
    trials: int = 1, *, timeout_s: float = 2.0, speedup: float = 5.0, parallel: bool = False
) -> ScenarioResult:
    """The ground station goes silent right after AUTO. FS_GCS_ENABLE=1: HOLD about
    FS_GCS_TIMEOUT later, and the rover stops; FS_GCS_ENABLE=0: the mission completes."""
    t0 = time.monotonic()
    enables = [e for _ in range(trials) for e in (1, 0)]
    jobs: list[Callable[[], Trial]] = [
        lambda e=e: _gcs_lost_trial(e, timeout_s, speedup) for e in enables
    ]
    out = _run_trials(jobs, parallel)
    for enable, tr in zip(enables, out):
        tr.info["FS_GCS_ENABLE"] = enable
        log(f"gcs_lost enable={enable}: {tr.outcome} {tr.problems} {tr.info}")
    holds = [t.info.get("hold_after_s") for t in out if t.info.get("FS_GCS_ENABLE") == 1]
    return ScenarioResult("gcs_lost", out, time.monotonic() - t0, [f"HOLD after {holds} s"])


def _gcs_lost_trial(enable: int, timeout_s: float, speedup: float) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--speedup", f"{speedup:g}", "--start", START)
        listener = UdpListener()
        rig.stack.callback(listener.close)
        svc, gport = start_service(
            rig, port, "--clock", "vehicle", "--no-state", more_gcs=[f"udpout:{LO}:{listener.port}"]
        )
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        params = {"FS_GCS_ENABLE": enable, "FS_GCS_TIMEOUT": timeout_s}
        if not (_prepare_drive(gcs, sima(), checks, params) and _start_auto(gcs, checks)):
            return checks.trial()
        gcs.beating = False  # from here on the ground station is silent
        last_beat = gcs.last_beat
        while listener.recv(0.0):
            pass  # what was queued before AUTO
        seen_auto = False
        hold_text = hold_hb = complete = None
        reached: list[int] = []
        poses: list[tuple[float, float, float]] = []
        horizon = last_beat + (timeout_s + 4.0 if enable else 40.0)
        while time.monotonic() < horizon:
            for t, m in listener.recv(horizon - time.monotonic()):
                typ = m.get_type()
                if typ == "STATUSTEXT":
                    text = str(m.text)
                    if "ground station lost" in text and hold_text is None:
                        hold_text = t
                    if "Mission complete" in text and complete is None:
                        complete = t
                elif typ == "HEARTBEAT" and m.get_srcComponent() == 1:
                    seen_auto = seen_auto or m.custom_mode == modes.AUTO
                    if (
                        seen_auto
                        and m.custom_mode == modes.HOLD
                        and hold_hb is None
                        and complete is None
                    ):
                        hold_hb = t
                elif typ == "MISSION_ITEM_REACHED":
                    reached.append(int(m.seq))
                elif typ == "LOCAL_POSITION_NED":
                    poses.append((t, m.x, m.y))
            if enable and hold_hb is not None and time.monotonic() > hold_hb + 1.5:
                break
            if not enable and complete is not None:
                break
        checks.info["reached"] = reached
        if enable:
            hold = hold_text if hold_text is not None else hold_hb
            ok = checks.safe(
                hold is not None and hold_hb is not None,
                "no HOLD after the ground station went silent",
            )
            if ok:
                assert hold is not None
                after = hold - last_beat
                checks.info["hold_after_s"] = round(after, 2)
                checks.need(after >= timeout_s - 0.1, f"HOLD too early ({after:.2f} s)")
                checks.safe(after <= timeout_s + 1.5, f"HOLD too late ({after:.2f} s)")
                checks.need(
                    complete is None or complete > hold,
                    "mission completed before the failsafe: scenario too short",
                )
                still = [p for p in poses if hold + 0.3 <= p[0] <= hold + 1.3]
                if checks.need(len(still) >= 3, "no positions after HOLD"):
                    d = max(math.hypot(p[1] - still[0][1], p[2] - still[0][2]) for p in still)
                    checks.info["moved_after_hold_m"] = round(d, 4)
                    checks.safe(d < 0.005, f"rover still moving after HOLD ({d:.3f} m)")
        else:
            checks.need(hold_text is None, "went to HOLD although FS_GCS_ENABLE=0")
            checks.need(complete is not None, "mission did not complete without the GCS")
            checks.need(_in_order(reached, SIMA_WAYPOINTS), f"reached {reached}")
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc)
    return checks.trial()


# ---- scenario 5: sigkill_restart ------------------------------------------------------------
RESTART_PARAMS = {"FS_GCS_TIMEOUT": 7.5, "VFO_YAW_TOL": 0.004, "VFO_K1": 12.5}


def sigkill_restart(
    trials: int = 1, *, still_s: float = 2.0, speedup: float = 5.0
) -> ScenarioResult:
    """SIGKILL the service mid-mission, restart it on the same state dir: mission and
    parameters back, HOLD and disarmed, no motion for still_s, then the mission completes."""
    t0 = time.monotonic()
    out = [_sigkill_trial(still_s, speedup) for _ in range(trials)]
    for tr in out:
        log(f"sigkill_restart: {tr.outcome} {tr.problems} {tr.info}")
    return ScenarioResult("sigkill_restart", out, time.monotonic() - t0)


def _sigkill_trial(still_s: float, speedup: float) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        state = rig.dir / "state"
        _sim, port = start_sim(rig, "--speedup", f"{speedup:g}", "--start", START)
        gport = free_port()
        args = ("--clock", "vehicle", "--state-dir", str(state))
        svc, _ = start_service(rig, port, *args, gcs_port=gport)
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)  # closed below already; a second close is harmless
        gcs.wait_service()
        items = sima()
        if not (_prepare_drive(gcs, items, checks, RESTART_PARAMS) and _start_auto(gcs, checks)):
            return checks.trial()
        checks.need(_wait_reached(gcs, 2, 30.0), "way-point 2 never reached before the kill")
        svc.send_signal(signal.SIGKILL)
        svc.wait(5)
        gcs.close()
        svc2, _ = start_service(rig, port, *args, gcs_port=gport)
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        hb = gcs.wait_service()
        checks.safe(hb.custom_mode == modes.HOLD, f"restarted in mode {hb.custom_mode}, not HOLD")
        checks.safe(not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, "restarted armed")
        held = _download(gcs.conn)
        checks.safe(
            held is not None and same_mission(held, items),
            "mission after restart differs from the uploaded one",
        )
        for name, value in {"VFO_PROFILE": 1, **RESTART_PARAMS}.items():
            m = gcs.read_param(name)
            checks.safe(
                m is not None and _f32(m.param_value) == _f32(value),
                f"{name} after restart: {None if m is None else m.param_value}, want {value}",
            )
        first = gcs.position(5.0)
        if checks.need(first is not None, "no LOCAL_POSITION_NED after restart"):
            gcs.idle(0.3)
            p0 = gcs.position()
            samples = []
            deadline = time.monotonic() + still_s
            while time.monotonic() < deadline:
                m = gcs.recv(["LOCAL_POSITION_NED"], deadline - time.monotonic())
                if m is not None:
                    samples.append(m)
            if checks.need(p0 is not None and len(samples) >= 5, "too few positions"):
                assert p0 is not None
                d = max(math.hypot(m.x - p0.x, m.y - p0.y) for m in samples)
                checks.info["moved_while_disarmed_m"] = round(d, 6)
                checks.safe(d < 1e-3, f"rover moved {d:.4f} m after the restart, disarmed")
                span = (samples[-1].time_boot_ms - p0.time_boot_ms) / 1000
                checks.need(span > 0.5 * still_s, f"positions span only {span:.2f} s (sim)")
        hbs = [m for m in gcs.modes if m[1] != modes.HOLD or m[2]]
        checks.safe(not hbs, f"left HOLD/disarmed by itself: {hbs[:1]}")
        since = time.monotonic()
        if _start_auto(gcs, checks):
            _check_completion(gcs, checks, 60.0, since, expect=[5])
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc2)
    return checks.trial()


# ---- scenario 5b: state_store ---------------------------------------------------------------
_SAVER = r"""
import sys
from vfo_rt.io.state_store import StateStore
st = StateStore(sys.argv[1])
prev = st.load("s")
n = prev["n"] + 1 if isinstance(prev, dict) else 0
for i in range(n, n + 1_000_000):
    st.save("s", {"n": i, "pad": "x" * (i % 997), "sum": i * 7 + i % 997})
    if i == n:
        print("saving", flush=True)
"""


def state_store(kills: int = 20, *, seed: int = 1) -> ScenarioResult:
    """StateStore against interrupted writes: (a) the main file truncated at every byte offset
    and with every byte corrupted, load() must give the new or the previous copy; (b) a child
    process saving in a loop, SIGKILLed at random moments: load() gives a complete record,
    never older than the last one loaded."""
    from vfo_rt.io.state_store import StateStore

    t0 = time.monotonic()
    out: list[Trial] = []
    rng = random.Random(seed)
    tmp = Path(tempfile.mkdtemp(prefix="vfo-rel-state-"))
    quiet = logging.getLogger("vfo_rt.io.state_store")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # "using backup" is the expected outcome here, many times
    try:
        old = {"items": [{"seq": 0, "x": 1.5}], "current": 0, "nan": math.nan}
        new = {"items": [{"seq": 0, "x": -2.25}, {"seq": 1, "x": 3.0}], "current": 1}
        st = StateStore(tmp / "a")
        st.save("m", old)
        st.save("m", new)
        main = st.path("m")
        good = main.read_bytes()

        def judge(what: str, got: Any, allowed: list[Any]) -> Trial:
            if any(_same_json(got, a) for a in allowed):
                return Trial(SUCCESS)
            return Trial(CORRUPT, [f"{what}: load gave {str(got)[:60]!r}"])

        for k in range(len(good)):
            main.write_bytes(good[:k])
            out.append(judge(f"truncated at {k}", st.load("m"), [old]))
            bad = bytearray(good)
            bad[k] ^= 0xFF
            main.write_bytes(bytes(bad))
            out.append(judge(f"byte {k} flipped", st.load("m"), [old, new]))
        main.write_bytes(good)
        # A save over a corrupt main keeps the good backup.
        main.write_bytes(good[: len(good) // 2])
        st.save("m", {"third": 3})
        main.write_bytes(b"")
        out.append(judge("corrupt main, saved, main lost", st.load("m"), [old]))
        # (b) kill a saving process
        d = tmp / "b"
        last_n = -1
        for k in range(kills):
            p = subprocess.Popen(
                [sys.executable, "-c", _SAVER, str(d)],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
            try:
                ready, _, _ = select.select([p.stdout], [], [], 10.0)
                if not ready or not p.stdout or not p.stdout.readline():
                    out.append(Trial(CLEAN, [f"kill {k}: saver did not start"]))
                    continue
                time.sleep(rng.uniform(0.0, 0.05))
            finally:
                p.kill()
                p.wait(5)
                if p.stdout:
                    p.stdout.close()
            got = StateStore(d).load("s")
            ok = (
                isinstance(got, dict)
                and isinstance(got.get("n"), int)
                and got["n"] >= last_n
                and got.get("pad") == "x" * (got["n"] % 997)
                and got.get("sum") == got["n"] * 7 + got["n"] % 997
            )
            if ok:
                last_n = got["n"]
                out.append(Trial(SUCCESS, [], {"n": got["n"]}))
            else:
                out.append(Trial(CORRUPT, [f"kill {k}: load gave {str(got)[:60]!r}"]))
    finally:
        quiet.setLevel(level)
        shutil.rmtree(tmp, ignore_errors=True)
    notes = [
        f"{2 * len(good)} truncations/flips of a {len(good)} B file, {kills} kills,"
        f" {last_n + 1} saves"
    ]
    return ScenarioResult("state_store", out, time.monotonic() - t0, notes)


def _same_json(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_json(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_json(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


# ---- scenario 6: sim_restart ----------------------------------------------------------------
def sim_restart(trials: int = 1, *, speedup: float = 5.0) -> ScenarioResult:
    """The simulator stopped and started again on the same port under a running service."""
    t0 = time.monotonic()
    out = [_sim_restart_trial(speedup) for _ in range(trials)]
    for tr in out:
        log(f"sim_restart: {tr.outcome} {tr.problems} {tr.info}")
    return ScenarioResult("sim_restart", out, time.monotonic() - t0)


def _sim_restart_trial(speedup: float) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        # The simulator's default odometry rate is made 25 Hz, the service asks for 50 Hz:
        # 20 ms between samples shows it requested the streams again after the restart.
        sim_args = ("--speedup", f"{speedup:g}", "--start", START, "--odom-rate", "25")
        sim, port = start_sim(rig, *sim_args)
        svc, gport = start_service(rig, port, "--clock", "vehicle", "--no-state")
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if not _prepare_drive(gcs, sima(), checks):
            return checks.trial()
        last = gcs.position()
        old_ms = last.time_boot_ms if last is not None else 2**32
        t_stop = time.monotonic()
        rig.stop(sim)
        checks.need(gcs.wait_text(r"Odometry lost", 3.0, t_stop), "no 'Odometry lost'")
        gcs.idle(0.5)
        sim2, port2 = start_sim(rig, *sim_args, port=port)
        checks.info["restart_s"] = round(time.monotonic() - t_stop, 2)
        monitor = SimMonitor(port2)
        rig.stack.callback(monitor.close)
        back = gcs.wait_text(r"Odometry back", 10.0, t_stop)
        checks.need(back, "no 'Odometry back' after the simulator restarted")
        # the new simulator's clock starts at 0: the service must follow it back
        m = gcs.recv(["LOCAL_POSITION_NED"], 5.0, lambda m: m.time_boot_ms < old_ms)
        checks.need(m is not None, "service does not report the new simulator's time base")
        deadline = time.monotonic() + 5.0
        period = None
        while time.monotonic() < deadline:
            gcs.idle(0.2)
            ms = [s[1] for s in list(monitor.odom)[-20:]]
            if len(ms) >= 10:
                period = float(np.median(np.diff(ms)))
                if period <= 25:
                    break
        checks.info["sim_odometry_period_ms"] = period
        checks.need(
            period is not None and period <= 25,
            f"streams not requested again (ODOMETRY every {period} ms, default 40)",
        )
        since = time.monotonic()
        if _start_auto(gcs, checks):
            _check_completion(gcs, checks, 60.0, since)
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc)
            checks.info["texts"] = [t for _, t in gcs.texts][-10:]
        del sim2
    return checks.trial()


# ---- scenario 7: two_gcs --------------------------------------------------------------------
def two_gcs(trials: int = 1, *, items: int = 10, item_delay_s: float = 0.1) -> ScenarioResult:
    """Two ground stations upload at once: the second is refused while the first (slow, one
    item per request, item_delay_s late) is in progress, and the first completes."""
    t0 = time.monotonic()
    out: list[Trial] = []
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--start", START)
        _svc, gport = start_service(rig, port, "--no-state")
        a = trial_gcs(gport, sysid=255)
        b = trial_gcs(gport, sysid=254)
        rig.stack.callback(a.close)
        rig.stack.callback(b.close)
        a.wait_service()
        b.wait_service()
        rng = random.Random(7)
        for _ in range(trials):
            out.append(_two_gcs_trial(a, b, rng, items, item_delay_s))
            log(f"two_gcs: {out[-1].outcome} {out[-1].problems} {out[-1].info}")
    return ScenarioResult("two_gcs", out, time.monotonic() - t0)


def _slow_upload(
    conn: Any,
    items: Sequence[MissionItem],
    delay_s: float,
    midway: threading.Event,
    result: dict[str, Any],
) -> None:
    """Upload answering each request only after delay_s; result['ack'] = final ACK type."""
    from vfo_rt.mission.items import to_mission_item, to_mission_item_int

    me = conn.source_system
    deadline = time.monotonic() + 10.0 + len(items) * (delay_s + 1.0)
    conn.mav.send(mav.MAVLink_mission_count_message(1, 1, len(items), 0))
    while time.monotonic() < deadline:
        m = conn.recv_match(
            type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
            blocking=True,
            timeout=0.1,
        )
        if m is None or m.target_system != me or m.get_srcSystem() != 1:
            continue
        if m.get_type() == "MISSION_ACK":
            result["ack"] = int(m.type)
            return
        seq = int(m.seq)
        result.setdefault("requests", []).append(seq)
        if seq >= 2:
            midway.set()
        time.sleep(delay_s)
        enc = to_mission_item_int if m.get_type() == "MISSION_REQUEST_INT" else to_mission_item
        conn.mav.send(enc(replace(items[seq], seq=seq), 1, 1))
    result["ack"] = None


def _two_gcs_trial(a: GroundStation, b: GroundStation, rng: random.Random, n: int, delay_s: float) -> Trial:
    checks = Checks()
    items_a = random_mission(rng, n)
    items_b = random_mission(rng, max(5, n // 2))
    midway = threading.Event()
    result: dict[str, Any] = {}
    worker = threading.Thread(
        target=_slow_upload, args=(a.conn, items_a, delay_s, midway, result), daemon=True
    )
    worker.start()
    try:
        if checks.need(midway.wait(10.0), "first upload never got going"):
            try:
                upload(b.conn, items_b)
                checks.safe(False, "second ground station's upload accepted mid-transfer")
            except MissionTransferError as exc:
                checks.info["second"] = exc.result_name
                checks.safe(
                    exc.result_code == mav.MAV_MISSION_DENIED,
                    f"second upload failed with {exc.result_name}, not DENIED",
                )
            checks.info["in_progress"] = worker.is_alive()
            checks.need(worker.is_alive(), "first upload ended before the second was refused")
    finally:
        worker.join(30.0)
    ack = result.get("ack")
    checks.info["first_ack"] = ack
    checks.need(ack == mav.MAV_MISSION_ACCEPTED, f"first upload ended with {ack}")
    held = _download(b.conn)
    if ack == mav.MAV_MISSION_ACCEPTED:
        checks.safe(
            held is not None and same_mission(held, items_a),
            "after the first upload the vehicle holds something else",
        )
    # With the first one done, the second ground station may upload.
    try:
        upload(b.conn, items_b)
        held = _download(a.conn)
        checks.safe(held is not None and same_mission(held, items_b), "second upload mismatch")
    except MissionTransferError as exc:
        checks.need(False, f"second upload refused after the first finished: {exc}")
    return checks.trial()


# ---- scenario 8: soak -----------------------------------------------------------------------
# "tick p50 0.07 ms p99 0.7 ms max 7 ms" (log line) or "tick p99 0.22ms" (STATUSTEXT)
_TICK_RX = re.compile(r"tick(?: p50 [\d.]+ ?(?:ms|us|s))? p99 ([\d.]+) ?(ms|us|s)")
_UNIT = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


def parse_loop_stats(text: str) -> dict[str, float] | None:
    """The tick-time p99 (s) from a loop statistics text (the service's log line or its
    loop-stats STATUSTEXT), None if there is none."""
    m = _TICK_RX.search(text)
    if m is None:
        return None
    return {"tick_p99_s": float(m.group(1)) * _UNIT[m.group(2)]}


def _request_loop_stats(gcs: GroundStation) -> str | None:
    """MAV_CMD_REQUEST_MESSAGE(253): the loop-statistics STATUSTEXT, if the service has it."""
    since = time.monotonic()
    ack = gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, LOOP_STATS_MSG_ID, tries=1)
    if ack is None or ack.result != mav.MAV_RESULT_ACCEPTED:
        return None
    gcs.idle(0.3)
    texts = [t for ts, t in gcs.texts if ts >= since and re.search(r"(?i)loop|tick", t)]
    return " | ".join(texts) if texts else None


def soak(
    ticks: int = 1_000_000,
    *,
    rss_limit_mb: float = 5.0,
    rate_hz: int = 50,
    warmup_ticks: int | None = None,
) -> ScenarioResult:
    """Lockstep for `ticks` control ticks with telemetry on and SimA re-run in a loop: the
    service's RSS must grow < rss_limit_mb after warm-up and its tick rate stay flat."""
    t0 = time.monotonic()
    checks = Checks()
    period_ms = round(1000 / rate_hz)
    warm = warmup_ticks if warmup_ticks is not None else min(100_000, max(2_000, ticks // 10))
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--lockstep", "--start", START, "--odom-rate", str(rate_hz))
        svc, gport = start_service(
            rig, port, "--clock", "vehicle", "--rate-hz", str(rate_hz), "--no-state"
        )
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if not (_prepare_drive(gcs, sima(), checks) and _start_auto(gcs, checks)):
            return ScenarioResult("soak", [checks.trial()], time.monotonic() - t0)
        rss: list[tuple[int, int]] = []  # (tick, kB)
        cpu: list[tuple[int, float]] = []  # (tick, service CPU s): per-tick cost, load-proof
        rate: list[tuple[float, int]] = []  # (wall, tick)
        stats_start = stats_end = None
        last_check = 0.0
        sample_s = 1.0 if ticks >= 200_000 else 0.25  # RSS / CPU sampling period
        budget_s = 120.0 + ticks / 300.0  # far above the expected duration
        deadline = time.monotonic() + budget_s
        tick0: int | None = None  # the soak counts ticks from AUTO on
        tick = 0
        runs = seen = 0
        while tick < ticks and time.monotonic() < deadline:
            m = gcs.recv(["LOCAL_POSITION_NED"], 2.0)
            # completions from the ground station's log: other waits may have read them
            done = sum(1 for _, t in gcs.texts[seen:] if t.startswith("Mission complete"))
            seen = len(gcs.texts)
            if done:
                runs += done
                gcs.set_mode(modes.AUTO)  # again, from way-point 1
            if m is None:
                if svc.poll() is not None:
                    break
                continue
            if tick0 is None:
                tick0 = m.time_boot_ms // period_ms
            tick = m.time_boot_ms // period_ms - tick0
            now = time.monotonic()
            rate.append((now, tick))
            if tick >= warm and now - last_check >= sample_s:
                last_check = now
                kb, c = rss_kb(svc.pid), cpu_s(svc.pid)
                if kb is not None:
                    rss.append((tick, kb))
                if c is not None:
                    cpu.append((tick, c))
                if stats_start is None:
                    stats_start = _request_loop_stats(gcs) or ""
        if tick >= ticks:
            stats_end = _request_loop_stats(gcs) or ""
            kb = rss_kb(svc.pid)
            if kb is not None:
                rss.append((tick, kb))
        wall = time.monotonic() - t0
        checks.info["ticks"] = tick
        checks.info["mission_runs"] = runs
        checks.need(tick >= ticks, f"only {tick} of {ticks} ticks in {wall:.0f} s")
        checks.need(svc.poll() is None, "service died")
        checks.need(runs >= 1, "no mission completed during the soak")
        if checks.need(len(rss) >= 2, "too few RSS samples"):
            growth = (rss[-1][1] - rss[0][1]) / 1024
            checks.info["rss_mb"] = [round(rss[0][1] / 1024, 1), round(rss[-1][1] / 1024, 1)]
            checks.info["rss_growth_mb"] = round(growth, 2)
            checks.need(growth < rss_limit_mb, f"RSS grew {growth:.2f} MB after warm-up")
        after = [(w, t) for w, t in rate if t >= warm]
        if checks.need(len(after) >= 20, "too few tick samples"):
            k = max(2, len(after) // 5)
            first, last = after[:k], after[-k:]
            r1 = (first[-1][1] - first[0][1]) / max(first[-1][0] - first[0][0], 1e-9)
            r2 = (last[-1][1] - last[0][1]) / max(last[-1][0] - last[0][0], 1e-9)
            checks.info["ticks_per_s"] = [round(r1), round(r2)]
            # the whole course, in tenths: a trend shows as a steady fall, load as scatter
            n = len(after)
            tenths = [
                after[n * j // 10 : max(n * (j + 1) // 10, n * j // 10 + 2)] for j in range(10)
            ]
            checks.info["ticks_per_s_tenths"] = [
                round((w[-1][1] - w[0][1]) / max(w[-1][0] - w[0][0], 1e-9))
                for w in tenths
                if len(w) >= 2
            ]
            checks.need(r2 >= 0.5 * r1, f"tick rate fell from {r1:.0f}/s to {r2:.0f}/s")
        if len(cpu) >= 10:
            k = max(2, len(cpu) // 5)
            c1 = (cpu[k - 1][1] - cpu[0][1]) / max(cpu[k - 1][0] - cpu[0][0], 1)
            c2 = (cpu[-1][1] - cpu[-k][1]) / max(cpu[-1][0] - cpu[-k][0], 1)
            checks.info["cpu_us_per_tick"] = [round(c1 * 1e6, 1), round(c2 * 1e6, 1)]
            checks.need(
                c2 <= 2 * c1 + 20e-6, f"CPU per tick grew {c1 * 1e6:.0f} -> {c2 * 1e6:.0f} us"
            )
        # The service's own tick-time statistics: the STATUSTEXT on request if it has one,
        # else its 10 s log line.
        reports = [s for line in rig.output(svc).splitlines() if (s := parse_loop_stats(line))]
        s1 = parse_loop_stats(stats_start or "")
        s2 = parse_loop_stats(stats_end or "")
        source = "STATUSTEXT"
        if (s1 is None or s2 is None) and len(reports) >= 2:
            s1, s2, source = reports[min(1, len(reports) - 2)], reports[-1], "log"
        checks.info["loop_stats_text"] = [stats_start, stats_end]
        if s1 is not None and s2 is not None:
            checks.info["tick_p99_ms"] = [
                round(s1["tick_p99_s"] * 1e3, 3),
                round(s2["tick_p99_s"] * 1e3, 3),
                source,
            ]
            checks.need(
                s2["tick_p99_s"] <= 2 * s1["tick_p99_s"] + 5e-4,
                f"tick p99 grew {s1['tick_p99_s'] * 1e3:.3f} -> {s2['tick_p99_s'] * 1e3:.3f} ms",
            )
        if checks.live:
            checks.info["service_log"] = rig.tail(svc)
    tr = checks.trial()
    log(f"soak: {tr.outcome} {tr.problems} {tr.info}")
    i = tr.info
    notes = [
        f"{i.get('ticks')} ticks in {time.monotonic() - t0:.0f} s",
        f"RSS {i.get('rss_mb')} MB",
        f"ticks/s {i.get('ticks_per_s')}",
        f"CPU/tick {i.get('cpu_us_per_tick')} us",
        f"tick p99 {i.get('tick_p99_ms')} ms",
    ]
    return ScenarioResult("soak", [tr], time.monotonic() - t0, notes)


# ---- the report -----------------------------------------------------------------------------
DEFAULT_TRIALS = {
    "upload_loss": 100,
    "odom_faults": 3,
    "vehicle_cut": 3,
    "gcs_lost": 3,
    "sigkill_restart": 3,
    "state_store": 100,  # kills; the byte offsets come on top
    "sim_restart": 3,
    "two_gcs": 5,
}
SCENARIOS = [*DEFAULT_TRIALS, "soak"]


def run(name: str, trials: int | None, soak_ticks: int) -> ScenarioResult:
    n = trials if trials is not None else DEFAULT_TRIALS.get(name, 1)
    if name == "soak":
        return soak(soak_ticks)
    if name == "state_store":
        return state_store(kills=n)
    fn: Callable[[int], ScenarioResult] = globals()[name]
    return fn(n)


def format_table(results: Sequence[ScenarioResult]) -> str:
    head = ("scenario", "trials", "successes", "clean failures", "corruptions", "time", "notes")
    rows = [head]
    for r in results:
        rows.append(
            (
                r.name,
                str(len(r.trials)),
                str(r.successes),
                str(r.clean_failures),
                str(r.corruptions),
                f"{r.seconds:.0f} s",
                "; ".join(r.notes),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(head) - 1)]
    lines = []
    for k, row in enumerate(rows):
        cells = [
            c.rjust(w) if 0 < i < len(widths) else c.ljust(w)
            for i, (c, w) in enumerate(zip(row, widths))
        ]
        lines.append("  ".join([*cells, row[-1]]).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths) + "  -----")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.reliability", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument(
        "--trials",
        type=int,
        default=None,
        help="trials per scenario (default: upload_loss 100, state_store 100 kills, "
        "two_gcs 5, the others 3)",
    )
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(SCENARIOS)}")
    ap.add_argument("--soak-ticks", type=int, default=1_000_000, help="soak length (1e6)")
    args = ap.parse_args(argv)
    names = SCENARIOS
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in SCENARIOS]
        if unknown:
            ap.error(f"unknown scenario(s) {unknown}; known: {','.join(SCENARIOS)}")
    if args.trials is not None and args.trials < 1:
        ap.error("--trials must be >= 1")
    results = []
    for name in names:
        log(f"== {name}")
        try:
            res = run(name, args.trials, args.soak_ticks)
        except Exception as exc:  # noqa: BLE001 - a broken rig is reported, not fatal
            res = ScenarioResult(
                name, [Trial(CLEAN, [f"scenario crashed: {exc!r}"])], 0.0, [f"crashed: {exc!r}"]
            )
        for p in res.problems:
            log(f"   {name}: {p}")
        results.append(res)
    print(format_table(results), flush=True)
    return 1 if any(r.corruptions for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
