"""Loop timing and odometry age: the real Service, in this process, against vfo-sim.

The Service runs here with WallClock and its real links (TCP to a vfo-sim process in real time
at --odom-rate R, UDP telemetry to a socket nobody reads fast), flying laps of a rectangle: a
mission long enough to keep the controller stepping throughout, restored from a state
directory, then armed and switched to AUTO through the methods the command server calls. Its
own LoopStats give the period error; time.process_time() of this process gives its CPU
(nothing else runs here meanwhile). Baseline: a naive loop in the same run against a fresh
simulator, `tick(); time.sleep(T)`, the same Service doing the same work per tick.

Period error = tick start - k-th deadline t0 + k T (for the naive loop this includes its drift:
it never looks at the clock). Overruns: the Service's Deadlines count; for the naive loop the
periods it lost against the nominal rate. At 100 Hz, the rate with targets, the figures are
the median of three runs. Rows named "what-if" or "floor" are not the product: they measure a
proposed change (or the bare platform, in a separate run beside the service, with each
service overrun matched against the bare loop's stalls) to show what it would give.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tools.bench_common import (
    BenchConfig,
    Result,
    Row,
    Target,
    at_most,
    lap_items,
    processes,
    start_sim,
)
from vfo_rt.io import affinity
from vfo_rt.io.clock import WallClock
from vfo_rt.mavlink import modes
from vfo_rt.testing import Harness

RATES = (50.0, 100.0, 200.0, 500.0)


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
    res, why = svc.arm(False)
    if res != 0:
        raise RuntimeError(f"arm refused: {why}")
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
                                f"{seconds:g}"], stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL, text=True) if floor else None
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
                          late=list(svc.loop.deadlines.recent_overruns), steal_s=st1 - st0)
            if bare is not None:
                out, _ = bare.communicate(timeout=seconds + 30)
                run.floor = LoopRun(**json.loads(out))
            return run
        finally:
            svc.close()
            sink.close()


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


def bare_clock_run(rate_hz: float, seconds: float) -> LoopRun:
    """The platform's floor: WallClock.sleep_until on the Deadlines grid, no work, no I/O."""
    from vfo_rt.io.clock import Deadlines, LoopStats
    wall = WallClock()
    T = 1.0 / rate_hz
    n = round(seconds * rate_hz)
    stats = LoopStats(T, capacity=n)
    stalls: list[tuple[float, float]] = []
    w0, c0 = time.monotonic(), time.process_time()
    dl = stats.deadlines = Deadlines(T, wall.now())
    for _ in range(n):
        target = dl.next()
        wall.sleep_until(target)
        start = wall.now()
        stats.record(start - target, 0.0)
        if start - target >= STALL_S:
            stalls.append((start, start - target))
        dl.after_tick(wall.now())
    w1, c1 = time.monotonic(), time.process_time()
    s = stats.summary()
    return LoopRun(rate_hz, w1 - w0, n, s["err_p50_s"], s["err_p99_s"], s["err_p999_s"],
                   s["err_max_s"], 0.0, 0.0, int(s["overruns"]), (c1 - c0) / (w1 - w0),
                   late=stalls)


def breakdown(rate_hz: float, seconds: float) -> tuple[dict[str, float], str]:
    """Where the loop's CPU goes, per tick: (CPU us per tick of the tick's parts, the reads
    between ticks, the clock's waiting and spinning and the rest, measured by wrapping them
    with thread_time(); cProfile's split by category from a second run, as text)."""
    import cProfile
    import pstats

    from tools.bench_profile import describe

    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, rate_hz, Path(tmp))
        try:
            acc: dict[str, float] = {}
            state = {"in_tick": False, "clock_depth": 0}
            cpu = time.thread_time

            def timed(name: str, fn: Any, where: str = "") -> Any:
                def wrapper(*args: Any) -> Any:
                    t0 = cpu()
                    try:
                        return fn(*args)
                    finally:
                        key = (f"tick: {name}" if state["in_tick"] else f"between ticks: {name}"
                               ) if where == "both" else name
                        acc[key] = acc.get(key, 0.0) + cpu() - t0
                return wrapper

            def clock_fn(fn: Any) -> Any:  # outermost call only (wait_readable calls sleep_until)
                def wrapper(*args: Any) -> Any:
                    state["clock_depth"] += 1
                    t0 = cpu()
                    try:
                        return fn(*args)
                    finally:
                        state["clock_depth"] -= 1
                        if state["clock_depth"] == 0:
                            k = "between ticks: select + spin (WallClock)"
                            acc[k] = acc.get(k, 0.0) + cpu() - t0
                return wrapper

            def tick_fn(fn: Any) -> Any:
                def wrapper(*args: Any) -> Any:
                    state["in_tick"] = True
                    t0 = cpu()
                    try:
                        return fn(*args)
                    finally:
                        state["in_tick"] = False
                        acc["tick total"] = acc.get("tick total", 0.0) + cpu() - t0
                return wrapper

            svc.read_links = timed("read_links (poll, decode, dispatch)", svc.read_links, "both")
            for e in svc.sched.entries:
                e.fn = timed(f"tick: job {e.task.name}", e.fn)
            svc.tick = tick_fn(svc.tick)
            svc.wall.wait_readable = clock_fn(svc.wall.wait_readable)
            svc.wall.sleep_until = clock_fn(svc.wall.sleep_until)
            n = round(seconds * rate_hz)
            c0 = cpu()
            svc.run(None, max_ticks=svc.counters.ticks + n)
            total = cpu() - c0
            parts = {k: v for k, v in acc.items() if k.startswith("tick: ")}
            out = {k: v / n * 1e6 for k, v in acc.items()}
            out["tick: rest (scheduler, flush)"] = (acc["tick total"] - sum(parts.values())) / n * 1e6
            out["loop bookkeeping (stats, deadlines, phase lock)"] = (
                total - acc["tick total"] - sum(v for k, v in acc.items()
                                                if k.startswith("between ticks"))) / n * 1e6
            out["all"] = total / n * 1e6
            del svc.read_links, svc.tick, svc.wall.wait_readable, svc.wall.sleep_until
            prof = cProfile.Profile(time.process_time)
            prof.enable()
            svc.run(None, max_ticks=svc.counters.ticks + n)
            prof.disable()
            text = describe(pstats.Stats(prof), per=n, unit="us/tick")
        finally:
            svc.close()
            sink.close()
    return out, text


def hot_path(repeats: int = 7, n: int = 2000) -> dict[str, float]:
    """CPU us per operation of the per-tick hot path, each alone (no network, no scheduler):
    decode one ODOMETRY frame (pymavlink parser, as links.py feeds it), take the sample
    (FirmwareSide.handle), one controller step (SimA), build + pack the setpoint, and send its
    bytes on a TCP loopback socket."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from tools.bench_common import sima_plan
    from tools.bench_control import sima_poses
    from vfo_rt.core.vfo import ControllerConfig, Limits, VfoController
    from vfo_rt.mavlink.firmware_side import FirmwareSide

    enc = mav.MAVLink(None, 1, 1)
    odom = mav.MAVLink_odometry_message(
        123_456_000, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, -3.2, 3.1, 0.0,
        [0.99, 0.0, 0.0, 0.1], 0.4, 0.0, 0.0, 0.0, 0.0, 0.3, [math.nan] + [0.0] * 20,
        [math.nan] + [0.0] * 20, 0, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)
    frame = bytes(odom.pack(enc))
    dec = mav.MAVLink(None, 1, 191)
    dec.robust_parsing = True
    fw = FirmwareSide(1)
    msg = dec.parse_buffer(frame)[0]
    plan = sima_plan()
    poses = sima_poses()[:n]
    cfg = ControllerConfig(limits=Limits(omega_max_radps=2.0))
    out_enc = mav.MAVLink(None, 1, 191)
    wire = bytes(fw.setpoint(0.1, 0.4, 123456).pack(out_enc))
    server = socket.create_server(("127.0.0.1", 0))
    client = socket.create_connection(server.getsockname())
    client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    peer, _ = server.accept()
    peer.setblocking(False)

    def per_op(fn: Any) -> float:
        t0 = time.process_time_ns()
        fn()
        return (time.process_time_ns() - t0) / n / 1e3

    def decode() -> None:
        for _ in range(n):
            dec.parse_buffer(frame)

    def take() -> None:
        for _ in range(n):
            fw.handle(msg, 1.0)

    def control() -> None:
        step = VfoController(plan, cfg).step
        for t, th, x, y in poses:
            step(t, th, x, y)

    def encode() -> None:
        for _ in range(n):
            fw.setpoint(0.1, 0.4, 123456).pack(out_enc)

    def send() -> None:
        for i in range(n):
            client.send(wire)
            if i % 64 == 63:
                _drain(peer)

    try:
        fns = {"decode ODOMETRY frame": decode, "FirmwareSide.handle": take,
               "VfoController.step": control, "build + pack setpoint": encode,
               "send setpoint (TCP)": send}
        got: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(repeats):
            for k, fn in fns.items():
                got[k].append(per_op(fn))
                _drain(peer)
    finally:
        for sck in (client, peer, server):
            sck.close()
    return {k: sorted(v)[len(v) // 2] for k, v in got.items()}


def _seconds(cfg: BenchConfig) -> float:
    return 1.0 if cfg.tiny else (3.0 if cfg.quick else 30.0)


def bench_loop(cfg: BenchConfig) -> Result:
    res = Result()
    secs = _seconds(cfg)
    rates = (100.0,) if cfg.tiny else RATES
    svc100: LoopRun | None = None
    for rate in rates:
        # The targeted rate: the median of 3 runs (as the targets are stated); others: one run
        n_runs = 3 if rate == 100.0 and not (cfg.tiny or cfg.quick) else 1
        runs = [_service_run(rate, secs) for _ in range(n_runs)]
        svc = median_run(runs)
        nai = _naive_run(rate, secs)
        if rate == 100.0:
            svc100 = svc
        hz = f"loop {rate:g} Hz"
        tgt = rate == 100.0

        def t(limit_ms: float, text: str, on: bool = tgt) -> Target | None:
            return at_most(limit_ms * 1e-3, text) if on else None

        better = Target("<= 0.2 ms, <= baseline/2",
                        lambda v, b: v <= 0.2e-3 and b is not None and v <= 0.5 * b)
        res.rows += [
            Row(f"{hz} period error p50", svc.err_p50_s, "ms", nai.err_p50_s, "naive", scale=1e3),
            Row(f"{hz} period error p99", svc.err_p99_s, "ms", nai.err_p99_s, "naive",
                better if tgt else None, scale=1e3),
            Row(f"{hz} period error p99.9", svc.err_p999_s, "ms", nai.err_p999_s, "naive",
                t(1.0, "<= 1 ms"), scale=1e3),
            Row(f"{hz} period error max", svc.err_max_s, "ms", nai.err_max_s, "naive", scale=1e3),
            Row(f"{hz} overruns", svc.overruns, "", nai.overruns, "naive: lost periods",
                at_most(0, "0") if tgt else None),
            Row(f"{hz} CPU share of one core", svc.cpu_share, "%", nai.cpu_share, "naive",
                at_most(0.05, "<= 5 %") if tgt else None, scale=100.0),
        ]
        if n_runs > 1:
            res.notes.append(
                f"{hz}: median of {n_runs} runs of {secs:g} s, overruns summed over them; per run "
                "p99 / p99.9 / max ms, overruns: " + "; ".join(
                    f"{r.err_p99_s * 1e3:.3f} / {r.err_p999_s * 1e3:.3f} / "
                    f"{r.err_max_s * 1e3:.2f}, {r.overruns}" for r in runs))
        res.notes.append(
            f"{hz}: {svc.ticks} ticks in {svc.seconds:.1f} s, tick p50 {svc.tick_p50_s * 1e3:.3f}"
            f" ms p99 {svc.tick_p99_s * 1e3:.3f} ms, driving={svc.driving}; naive: achieved "
            f"{nai.ticks / nai.seconds:.1f} Hz, interval |dt-T| p99 {nai.interval_p99_s * 1e3:.3f}"
            f" ms, tick p50 {nai.tick_p50_s * 1e3:.3f} ms")
    if svc100 is not None:
        res.notes.append(
            f"loop 100 Hz: overruns (monotonic s, ms late): {_late(svc100.late)}; hypervisor "
            f"steal during the run {svc100.steal_s * 1e3:.0f} ms (all CPUs)")
    if not cfg.tiny:
        assert svc100 is not None
        # A second 100 Hz run with the bare clock loop beside it in another process: the
        # platform's floor, and whether an overrun was the machine's (both stalled at once).
        # Not the run above: a third process waking at the same rate competes for the two
        # CPUs at the same instants and adds its own tail.
        beside = _service_run(100.0, secs, floor=True)
        assert beside.floor is not None
        floor = beside.floor
        res.rows += [
            Row("floor: bare clock loop 100 Hz period error p99", floor.err_p99_s, "ms",
                beside.err_p99_s, "service beside it", scale=1e3),
            Row("floor: bare clock loop 100 Hz period error p99.9", floor.err_p999_s, "ms",
                beside.err_p999_s, "service beside it", scale=1e3),
            Row("floor: service overruns during a stall the bare loop saw too",
                coinciding(beside.late, floor.late, 0.01), "", beside.overruns,
                "all its overruns"),
        ]
        res.notes.append(
            f"service beside the bare loop at 100 Hz: overruns {_late(beside.late)}; bare loop "
            f"stalls >= {STALL_S * 1e3:g} ms: {_late(floor.late)}; steal "
            f"{beside.steal_s * 1e3:.0f} ms")
        res.notes.append(
            f"floor (tools.bench_loop.bare_clock_run: WallClock.sleep_until alone, no work, in "
            f"another process during the 100 Hz service run) at 100 Hz: err p99 "
            f"{floor.err_p99_s * 1e3:.3f} ms p99.9 {floor.err_p999_s * 1e3:.3f} ms max "
            f"{floor.err_max_s * 1e3:.3f} ms, CPU {floor.cpu_share * 100:.2f} %")
        if can_realtime():
            rt = _service_run(100.0, secs, fifo=True)
            res.rows += [
                Row("what-if: loop 100 Hz period error p99, SCHED_FIFO", rt.err_p99_s, "ms",
                    svc100.err_p99_s, "as is", scale=1e3),
                Row("what-if: loop 100 Hz period error p99.9, SCHED_FIFO", rt.err_p999_s, "ms",
                    svc100.err_p999_s, "as is", scale=1e3),
            ]
            res.notes.append(
                f"what-if SCHED_FIFO 10 (service loop only) at 100 Hz: err p99 "
                f"{rt.err_p99_s * 1e3:.4f} ms p99.9 {rt.err_p999_s * 1e3:.4f} ms max "
                f"{rt.err_max_s * 1e3:.3f} ms, overruns {rt.overruns}, CPU {rt.cpu_share * 100:.2f} %")
        else:
            res.notes.append("what-if SCHED_FIFO skipped: no permission to set it")
        if len(affinity.allowed_cpus() or ()) > 1:
            n_iso = 3 if not cfg.quick else 1
            for placement, label, text in (
                    ("own", "own CPU (--cpus)", "service on its own CPU, vfo-sim on the other"),
                    ("shared", "one CPU with the simulator", "service and vfo-sim on one CPU")):
                iso = median_run([_service_run(100.0, secs, placement=placement)
                                  for _ in range(n_iso)])
                res.rows += [
                    Row(f"what-if: loop 100 Hz period error p99, {label}", iso.err_p99_s, "ms",
                        svc100.err_p99_s, "as is", scale=1e3),
                    Row(f"what-if: loop 100 Hz period error p99.9, {label}", iso.err_p999_s,
                        "ms", svc100.err_p999_s, "as is", scale=1e3),
                ]
                res.notes.append(
                    f"what-if {text} (median of {n_iso}) at 100 Hz: err p99 "
                    f"{iso.err_p99_s * 1e3:.4f} ms p99.9 {iso.err_p999_s * 1e3:.4f} ms max "
                    f"{iso.err_max_s * 1e3:.3f} ms, overruns {iso.overruns}, CPU "
                    f"{iso.cpu_share * 100:.2f} %, steal {iso.steal_s * 1e3:.0f} ms")
        for k, v in hot_path().items():
            res.rows.append(Row(f"hot path per tick: {k}", v, "us CPU"))
        jobs, prof = breakdown(100.0, 2.0 if cfg.quick else 5.0)
        parts = ", ".join(f"{k} {v:.1f}" for k, v in jobs.items() if v >= 0.05)
        res.notes.append(f"loop 100 Hz CPU per tick, us (thread_time around each part): {parts}")
        res.notes.append(f"loop 100 Hz per tick, CPU (cProfile, inflated ~3x): {prof}")
    return res


def median_run(runs: list[LoopRun]) -> LoopRun:
    """Per-figure medians of repeated runs; overruns, overrun times and steal are summed."""
    if len(runs) == 1:
        return runs[0]

    def med(name: str) -> float:
        v = sorted(getattr(r, name) for r in runs)
        return v[len(v) // 2]

    r0 = runs[0]
    return LoopRun(r0.rate_hz, med("seconds"), int(med("ticks")), med("err_p50_s"),
                   med("err_p99_s"), med("err_p999_s"), med("err_max_s"), med("tick_p50_s"),
                   med("tick_p99_s"), sum(r.overruns for r in runs), med("cpu_share"),
                   all(r.driving for r in runs), late=[e for r in runs for e in r.late],
                   steal_s=sum(r.steal_s for r in runs))


def _late(events: list[tuple[float, float]]) -> str:
    return ", ".join(f"{t:.2f} s {x * 1e3:.1f} ms late" for t, x in events) or "none"


def _pct(values: list[float], p: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(p / 100.0 * len(v)) - 1))]


# --- odometry age ---------------------------------------------------------------------------
def has_phase_lock() -> bool:
    from vfo_rt.service.service import ServiceConfig

    return "phase_lock" in ServiceConfig.__dataclass_fields__


def _age_session(rate_hz: float, seconds: float, phase_lock: bool | None) -> list[float]:
    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, rate_hz, Path(tmp), phase_lock=phase_lock)
        try:
            _run_for(svc, 3.0)  # time for a phase lock to settle
            svc.odom_age.clear()
            _run_for(svc, seconds)
            return list(svc.odom_age)
        finally:
            svc.close()
            sink.close()


def bench_odom_age(cfg: BenchConfig) -> Result:
    """Pooled over several sessions: the phase between the firmware's samples and the loop's
    ticks is set anew by each connection, so one session shows one phase only. Baseline: the
    same loop with its phase lock off (ServiceConfig.phase_lock=False, --no-phase-lock)."""
    rate = 50.0
    sessions, secs = (1, 1.0) if cfg.tiny else ((2, 3.0) if cfg.quick else (4, 10.0))
    lockable = has_phase_lock()
    default: list[float] = []
    unlocked: list[float] = []
    per_session = []
    for _ in range(sessions):
        a = _age_session(rate, secs, None)
        b = _age_session(rate, secs, False) if lockable else []
        default += a
        unlocked += b
        per_session.append(f"{_pct(a, 50) * 1e3:.2f}/{_pct(b, 50) * 1e3:.2f}")
    base = "phase lock off" if lockable else ""
    res = Result([
        Row("odometry age at use p50 (50 Hz)", _pct(default, 50), "ms",
            _pct(unlocked, 50) if lockable else None, base, scale=1e3),
        Row("odometry age at use p99 (50 Hz)", _pct(default, 99), "ms",
            _pct(unlocked, 99) if lockable else None, base, at_most(2e-3, "< 2 ms"), scale=1e3),
    ])
    res.notes.append(
        f"odometry age: {sessions} fresh connections x {secs:g} s per variant, "
        f"{len(default)} samples; p50 ms per session (default/phase lock off): "
        f"{', '.join(per_session)}; max {max(default, default=math.nan) * 1e3:.2f} ms")
    if not lockable:
        res.notes.append("odometry age: this service has no phase_lock option; no baseline")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_loop")
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("floor", help="run the bare clock loop; print its figures as JSON")
    f.add_argument("rate_hz", type=float)
    f.add_argument("seconds", type=float)
    a = ap.parse_args(argv)
    run = bare_clock_run(a.rate_hz, a.seconds)
    print(json.dumps({k: v for k, v in asdict(run).items() if k != "floor"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
