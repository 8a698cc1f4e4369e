"""CPU per phase of a process, measured with thread_time() around named calls (not cProfile).

    python -m tools.bench_split OUT.json -m MODULE [ARGS...]

Before MODULE runs, the methods in PHASES are wrapped; each wrapper charges its call's own
thread CPU time (its callees that are wrapped too are charged to them, not to it) to a phase.
What no wrapper covers is "unwrapped". Timing starts at the first SIGUSR1 and stops at the
second, as tools.bench_profile; OUT.json gets {phase: [seconds, calls]} and the wrappers' own
cost per call (calibrated at the end), so the reader can subtract it. Only a few calls per step
are wrapped (about 20), so the inflation stays a few us per step, unlike cProfile's.
"""

from __future__ import annotations

import functools
import importlib
import json
import runpy
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

# (module, class or "" for a module function, attribute, phase)
SERVICE = (
    ("vfo_rt.io.clock", "WallClock", "wait_readable", "wait: select"),
    ("vfo_rt.service.service", "Service", "fds", "loop: fds()"),
    ("vfo_rt.io.link", "Link", "poll", "read: link poll (observers, bookkeeping)"),
    ("vfo_rt.io.stream_links", "TcpClientLink", "_read", "read: recv syscall"),
    ("vfo_rt.io.udp_link", "UdpLink", "_poll", "read: udp poll (recv syscalls)"),
    ("vfo_rt.io.link", "Link", "_feed", "decode: _feed"),
    ("vfo_rt.io.fast_decode", "", "parse_buffer", "decode: parse_buffer"),
    ("vfo_rt.mavlink.firmware_side", "FirmwareSide", "handle", "dispatch: FirmwareSide.handle"),
    ("vfo_rt.service.router", "Forwarder", "from_firmware", "dispatch: forwarder"),
    ("vfo_rt.service.router", "Router", "handle", "dispatch: ground stations"),
    ("vfo_rt.service.service", "Service", "read_links", "dispatch: read_links rest"),
    ("vfo_rt.service.service", "Service", "step", "loop: step() rest"),
    ("vfo_rt.service.scheduler", "Scheduler", "run", "scheduler bookkeeping"),
    ("vfo_rt.service.pilot", "Pilot", "job_control", "control job: rest"),
    ("vfo_rt.core.vfo", "VfoController", "step", "control job: controller step"),
    ("vfo_rt.mavlink.firmware_side", "FirmwareSide", "setpoint", "encode: build setpoint"),
    ("vfo_rt.io.link", "Link", "send", "encode: Link.send rest"),
    ("vfo_rt.io.link", "MAVLink", "send", "encode: pymavlink send rest"),
    ("pymavlink.dialects.v20.ardupilotmega", "MAVLink_message", "pack", "encode: pack"),
    ("vfo_rt.io.link", "Link", "send_bytes", "send: send_bytes (observers, stats)"),
    ("vfo_rt.io.link", "_Stream", "put", "send: socket send syscall"),
    ("vfo_rt.service.service", "Service", "job_telemetry", "telemetry job"),
    ("vfo_rt.service.service", "Service", "job_protocols", "protocols job"),
    ("vfo_rt.service.service", "Service", "job_failsafes", "failsafes job"),
    ("vfo_rt.service.service", "Service", "job_vehicle_upkeep", "vehicle upkeep job"),
    ("vfo_rt.service.service", "Service", "job_loop_report", "loop report job"),
    ("vfo_rt.service.service", "Service", "flush", "flush: to ground stations"),
    ("vfo_rt.service.router", "Forwarder", "flush", "flush: forwarder"),
    ("vfo_rt.service.loop", "Loop", "run_vehicle_clock", "loop: bookkeeping"),
)
SIMULATOR = (
    ("firmware_sim.transport", "MavIO", "wait", "wait: select"),
    ("firmware_sim.transport", "MavIO", "poll", "read: MavIO.poll rest"),
    ("vfo_rt.io.link", "Link", "poll", "read: link poll (observers, bookkeeping)"),
    ("vfo_rt.io.stream_links", "TcpServerLink", "_poll", "read: epoll + recv syscalls"),
    ("vfo_rt.io.link", "Link", "_feed", "decode: _feed"),
    ("vfo_rt.io.fast_decode", "", "parse_buffer", "decode: parse_buffer"),
    ("firmware_sim.vehicle", "Vehicle", "handle", "dispatch: Vehicle.handle"),
    ("firmware_sim.vehicle", "Vehicle", "step", "vehicle step: rest"),
    ("vfo_rt.core.plant", "Plant", "step", "vehicle step: plant"),
    ("vfo_rt.core.sensor", "OdometrySensor", "sample", "vehicle step: sensor"),
    ("firmware_sim.streams", "Streams", "due", "vehicle step: streams due"),
    ("vfo_rt.mavlink.mission_server", "MissionServer", "poll", "vehicle step: mission poll"),
    ("firmware_sim.vehicle", "Vehicle", "_build", "build: 10 Hz pose messages"),
    ("firmware_sim.telemetry", "", "odometry", "build: ODOMETRY"),
    ("firmware_sim.transport", "MavIO", "send", "encode: MavIO.send rest"),
    ("vfo_rt.io.link", "Link", "send", "encode: Link.send rest"),
    ("vfo_rt.io.link", "MAVLink", "send", "encode: pymavlink send rest"),
    ("pymavlink.dialects.v20.ardupilotmega", "MAVLink_message", "pack", "encode: pack"),
    ("vfo_rt.io.link", "Link", "send_bytes", "send: send_bytes (observers, stats)"),
    ("vfo_rt.io.link", "_Stream", "put", "send: socket send syscall"),
    ("firmware_sim.runner", "Runner", "_pump", "runner: _pump rest"),
    ("firmware_sim.runner", "Runner", "_step", "runner: _step rest"),
    ("firmware_sim.runner", "Runner", "_status_line", "runner: status line"),
    ("firmware_sim.runner", "Runner", "_run_lockstep", "runner: lockstep loop"),
)

cpu = time.thread_time
acc: dict[str, list[float]] = {}
_stack: list[float] = [0.0]  # child time accumulated per open frame
on = False


def _wrap(fn: Callable[..., Any], phase: str) -> Callable[..., Any]:
    cell = acc.setdefault(phase, [0.0, 0])

    @functools.wraps(fn)
    def wrapper(*a: Any, **k: Any) -> Any:
        if not on:
            return fn(*a, **k)
        stack = _stack
        stack.append(0.0)
        t0 = cpu()
        try:
            return fn(*a, **k)
        finally:
            dt = cpu() - t0
            child = stack.pop()
            cell[0] += dt - child
            cell[1] += 1
            stack[-1] += dt
    return wrapper


def install(table: tuple[tuple[str, str, str, str], ...]) -> None:
    for mod, cls, attr, phase in table:
        try:
            owner: Any = importlib.import_module(mod)
            if cls:
                owner = getattr(owner, cls)
            fn = owner.__dict__[attr] if cls else getattr(owner, attr)
        except (ImportError, AttributeError, KeyError):
            continue  # not in this version: the phase stays empty
        setattr(owner, attr, _wrap(fn, phase))


def overhead_s() -> float:
    """CPU one wrapped call adds (two thread_time calls, the stack), measured here."""
    global on
    f = _wrap(lambda: None, "_calibration")
    g: Callable[[], None] = lambda: None  # noqa: E731
    was, on = on, True
    n = 20000
    t0 = cpu()
    for _ in range(n):
        f()
    t1 = cpu()
    for _ in range(n):
        g()
    t2 = cpu()
    on = was
    acc.pop("_calibration", None)
    return max(0.0, ((t1 - t0) - (t2 - t1)) / n)


def main() -> None:
    if len(sys.argv) < 4 or sys.argv[2] != "-m":
        sys.exit(__doc__)
    out, module = sys.argv[1], sys.argv[3]
    sys.argv = [module, *sys.argv[4:]]
    install(SIMULATOR if module == "firmware_sim" else SERVICE)
    marks: list[float] = []

    def toggle(_sig: int, _frame: object) -> None:
        global on
        marks.append(time.process_time())
        on = len(marks) == 1

    signal.signal(signal.SIGUSR1, toggle)
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit:
        pass
    finally:
        total = marks[1] - marks[0] if len(marks) >= 2 else 0.0
        with open(out, "w") as f:
            json.dump({"phases": acc, "process_cpu_s": total,
                       "wrapper_overhead_s": overhead_s()}, f)


if __name__ == "__main__":
    main()
