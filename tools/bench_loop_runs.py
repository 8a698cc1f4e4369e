"""The loop benchmark's runs (see tools/bench_loop.py): the rig (the Service in this process
against vfo-sim), the Service's loop, the naive loop and the bare clock loop, each as a LoopRun.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tools.bench_common import (
    lap_items,
    processes,
    start_sim,
)
from vfo_rt.io import affinity
from vfo_rt.io.clock import WallClock
from vfo_rt.mavlink import modes
from vfo_rt.testing import Harness

RATES = (50.0, 100.0, 200.0, 500.0)
IN_PROGRESS = 5  # MAV_RESULT_IN_PROGRESS


@dataclass
class LoopRun:
    rate_hz: float
    seconds: float
    ticks: int
    err_p50_s: float
    err_p99_s: float
    err_p999_s: float
    err_max_s: float
    tick_p50_s: float
    tick_p99_s: float
    overruns: int
    cpu_share: float
    driving: bool = False
    interval_p99_s: float = math.nan  # |interval - T|, naive loop only
    floor: LoopRun | None = None  # a bare clock loop run concurrently in another process
    # (monotonic time, seconds late): the service's overruns; the bare loop's stalls
    late: list[tuple[float, float]] = field(default_factory=list)
    steal_s: float = math.nan  # CPU time the hypervisor took from this VM meanwhile, all CPUs
    late_counts: list[int] = field(default_factory=list)  # ticks later than each of LATE_S


LATE_S = (0.0005, 0.001)  # late-tick counts kept per run, beside the percentiles


STALL_S = 0.002  # the bare loop woke this late or more: a stall of the machine, not of ours


def host_steal_s() -> float:
    """Machine-wide steal time so far (/proc/stat, 'steal' column of the cpu line): time the
    hypervisor ran something else while this VM's CPUs wanted to run. nan where unknown."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def coinciding(overruns: list[tuple[float, float]], stalls: list[tuple[float, float]],
               period_s: float) -> int:
    """How many overruns overlap a stall of the bare loop in time. An overrun (end, late)
    covers [end - late - period, end]; a stall (start, late) covers [start - late, start]."""
    n = 0
    for end, late in overruns:
        a0, a1 = end - late - period_s, end
        if any(b - lb <= a1 and a0 <= b for b, lb in stalls):
            n += 1
    return n


def _rig(procs: Harness, rate_hz: float, state_dir: Path, wall: Any = None,
         phase_lock: bool | None = None, sim_cpus: str | None = None
         ) -> tuple[Any, socket.socket]:
    """A Service flying laps (lap_items) against a fresh real-time vfo-sim; returns (service,
    telemetry sink).
    wall: the Service's wall clock (None: its default); phase_lock: None = the default;
    sim_cpus: vfo-sim --cpus."""
    from vfo_rt.io.links import open_link
    from vfo_rt.io.state_store import StateStore
    from vfo_rt.service.service import COMPANION_COMPID, Service, ServiceConfig

    pin = [f"--cpus={sim_cpus}"] if sim_cpus else []
    _sim, port = start_sim(procs, f"--odom-rate={rate_hz:g}", *pin, start=(0.0, 0.0, 0.0))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    StateStore(state_dir).save("mission", {"items": [asdict(i) for i in lap_items()],
                                           "current": 0})
    vehicle = open_link(f"tcp:127.0.0.1:{port}", source_system=1,
                        source_component=COMPANION_COMPID)
    gcs = open_link(f"udpout:127.0.0.1:{sink.getsockname()[1]}", source_system=1,
                    source_component=1)
    extra = {} if phase_lock is None else {"phase_lock": phase_lock}
    config = ServiceConfig(rate_hz=rate_hz, clock="wall", state_dir=state_dir, **extra)
    svc = Service(config, vehicle, [gcs], wall=wall)
    deadline = time.monotonic() + 15.0
    while svc.fw.odom is None:  # connect, get the streams going
        if time.monotonic() > deadline:
            svc.close()
            raise RuntimeError("no odometry from vfo-sim")
        _run_for(svc, 0.1)
    # arming answers IN_PROGRESS until the autopilot reports armed + GUIDED (vfo-sim at once)
    res, why = svc.arm(False)
    while res == IN_PROGRESS and not svc.armed:
        if time.monotonic() > deadline:
            svc.close()
            raise RuntimeError("the firmware did not arm")
        _run_for(svc, 0.1)
    if res not in (0, IN_PROGRESS):
        raise RuntimeError(f"arm refused ({res}): {why}")
    res, why = svc.set_mode(modes.AUTO)
    if res != 0:
        raise RuntimeError(f"AUTO refused: {why}")
    _run_for(svc, 1.0)  # firmware in GUIDED and armed, the rover under way
    _drain(sink)
    return svc, sink


def _run_for(svc: Any, seconds: float) -> None:
    svc.run(None, max_ticks=svc.counters.ticks + max(1, round(seconds * svc.rate_hz)))


def _drain(sock: socket.socket) -> None:
    try:
        while True:
            sock.recv(65536)
    except BlockingIOError:
        pass


def can_realtime() -> bool:
    """May this process switch itself to SCHED_FIFO (root or CAP_SYS_NICE)?"""
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@contextmanager
def realtime(on: bool) -> Iterator[None]:
    """SCHED_FIFO priority 10 for this process while inside (the simulator stays SCHED_OTHER:
    it was started before)."""
    if not on:
        yield
        return
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    try:
        yield
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def _service_run(rate_hz: float, seconds: float, wall: Any = None, fifo: bool = False,
                 floor: bool = False, placement: str | None = None) -> LoopRun:
    """The Service's own run() loop for `seconds` (fifo: under SCHED_FIFO, a what-if; floor:
    with a bare clock loop at the same rate in another process meanwhile, so both see the same
    machine; placement, a what-if with `vfo-rt run --cpus` / `vfo-sim --cpus`: "own" puts the
    service on a CPU of its own and the simulator on the others, "shared" both on one CPU)."""
    allowed = affinity.allowed_cpus()
    own = max(allowed) if placement and allowed and len(allowed) > 1 else None
    rest = None
    if allowed and own is not None:
        rest = str(own) if placement == "shared" else affinity.format_cpus(allowed - {own})
    with processes() as procs, tempfile.TemporaryDirectory() as tmp, _pinned(own, allowed):
        svc, sink = _rig(procs, rate_hz, Path(tmp), wall, sim_cpus=rest)
        try:
            svc.stats.reset()
            n = round(seconds * rate_hz)
            bare = procs.start(["-m", "tools.bench_loop", "floor", f"{rate_hz:g}",
                                f"{seconds:g}", "--linger"], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                               text=True) if floor else None
            if bare is not None:
                # Its start-up (the interpreter, numpy) takes a CPU for ~0.1 s: begin once it
                # is looping, or the service's first ticks pay for it and the bare loop's not.
                _await_ready(bare)
            with realtime(fifo):
                st0 = host_steal_s()
                w0, c0 = time.monotonic(), time.process_time()
                svc.run(None, max_ticks=svc.counters.ticks + n)
                w1, c1 = time.monotonic(), time.process_time()
                st1 = host_steal_s()
            s = svc.stats.summary()
            run = LoopRun(rate_hz, w1 - w0, n, s["err_p50_s"], s["err_p99_s"], s["err_p999_s"],
                          s["err_max_s"], s["tick_p50_s"], s["tick_p99_s"], int(s["overruns"]),
                          (c1 - c0) / (w1 - w0), bool(getattr(svc, "driving", False)),
                          late=list(svc.loop.deadlines.recent_overruns), steal_s=st1 - st0,
                          late_counts=svc.stats.late_counts(*LATE_S))
            if bare is not None:  # it ticks on until told: its exit is not in our run
                out, _ = bare.communicate(timeout=seconds + 30)
                run.floor = LoopRun(**json.loads(out.strip().splitlines()[-1]))
            return run
        finally:
            svc.close()
            sink.close()


READY = "looping"  # the bare loop process's first line, once its loop begins


def _await_ready(p: subprocess.Popen, timeout_s: float = 30.0) -> None:
    assert p.stdout is not None
    ready, _, _ = select.select([p.stdout], [], [], timeout_s)
    line = p.stdout.readline().strip() if ready else ""
    if line != READY:
        raise RuntimeError(f"the bare clock loop did not start (said {line!r})")


@contextmanager
def _pinned(cpu: int | None, allowed: frozenset[int] | None) -> Iterator[None]:
    """This process on `cpu` while inside (None: unchanged), back to `allowed` afterwards."""
    if cpu is None or allowed is None:
        yield
        return
    affinity.pin_process(frozenset({cpu}))
    try:
        yield
    finally:
        affinity.pin_process(allowed)


def _naive_run(rate_hz: float, seconds: float) -> LoopRun:
    from vfo_rt.io.clock import LoopStats

    T = 1.0 / rate_hz
    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, rate_hz, Path(tmp))
        try:
            n = round(seconds * rate_hz)
            stats = LoopStats(T, capacity=n)
            starts = []
            mono, sleep, tick = time.monotonic, time.sleep, svc.tick
            w0, c0 = mono(), time.process_time()
            for k in range(n):
                start = mono()
                tick(start, start)
                stats.record(start - (w0 + k * T), mono() - start)
                starts.append(start)
                sleep(T)
            w1, c1 = mono(), time.process_time()
            s = stats.summary()
            lost = max(0, math.floor((starts[-1] - w0) / T) + 1 - n)
            jitter = sorted(abs(b - a - T) for a, b in zip(starts, starts[1:]))
            return LoopRun(rate_hz, w1 - w0, n, s["err_p50_s"], s["err_p99_s"], s["err_p999_s"],
                           s["err_max_s"], s["tick_p50_s"], s["tick_p99_s"], lost,
                           (c1 - c0) / (w1 - w0), bool(getattr(svc, "driving", False)),
                           jitter[min(len(jitter) - 1, math.ceil(0.99 * len(jitter)) - 1)])
        finally:
            svc.close()
            sink.close()


class _IdleHost:
    """The Host a Loop drives for the floor: nothing to do, one UDP socket that never
    receives (so the loop waits in select() as the service's does)."""

    def __init__(self, rate_hz: float) -> None:
        from types import SimpleNamespace

        self.wall = WallClock()
        self.rate_hz = rate_hz
        self.counters = SimpleNamespace(ticks=0, exceptions=0)
        self.fw = SimpleNamespace(odom_seq=0, odom=None)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.loop: Any = None  # the Loop driving it: its grid tells how late each tick began
        self.stalls: list[tuple[float, float]] = []

    def fds(self) -> list[int]:
        return [self.sock.fileno()]

    def stamped_fd(self) -> int | None:
        return None

    def read_links(self, wall_s: float, ready: Any = None) -> bool:
        return False

    def step(self, loop_s: float, wall_s: float, loop_jobs: bool = True, read: bool = False,
             waited: bool = False) -> None:
        self.counters.ticks += 1

    def tick(self, loop_s: float, wall_s: float, waited: bool = False) -> None:
        late = wall_s - self.loop.deadlines.next()  # the grid moves on after the tick
        if late >= STALL_S:
            self.stalls.append((wall_s, late))
        self.step(loop_s, wall_s)


def bare_clock_run(rate_hz: float, seconds: float,
                   on_start: Callable[[], None] | None = None,
                   linger: Callable[[], bool] | None = None) -> LoopRun:
    """The platform's floor: the service's own wall-clock loop (Loop.run_wall: the deadline
    grid, the learnt spin margin, select() on an idle socket, the short scheduler slice) with
    nothing to do, so that the ratio to it is what the service's work adds to the tail.
    on_start: called once set up, just before the first tick (the floor process says so);
    linger: after the timed ticks, go on ticking, untimed, while it returns True (so that the
    process ends after the run it is compared with, not during its last ticks)."""
    from vfo_rt.io.clock import LoopStats
    from vfo_rt.service.loop import Loop

    host = _IdleHost(rate_hz)
    loop = host.loop = Loop(host, phase_lock=False)
    n = round(seconds * rate_hz)
    loop.stats = LoopStats(1.0 / rate_hz, capacity=n)
    loop.run(False, max_ticks=1)  # sets up the grid (and collects once) before the timing
    loop.stats.reset()
    host.counters.ticks = 0
    if on_start is not None:
        on_start()
    try:
        w0, c0 = time.monotonic(), time.process_time()
        loop.run(False, max_ticks=n)
        w1, c1 = time.monotonic(), time.process_time()
        s = loop.stats.summary()
        late_counts = loop.stats.late_counts(*LATE_S)
        while linger is not None and linger():
            loop.run(False, max_ticks=host.counters.ticks + 1)
    finally:
        host.sock.close()
    return LoopRun(rate_hz, w1 - w0, n, s["err_p50_s"], s["err_p99_s"], s["err_p999_s"],
                   s["err_max_s"], 0.0, 0.0, int(s["overruns"]), (c1 - c0) / (w1 - w0),
                   late=host.stalls, late_counts=late_counts)
