"""The loop benchmark's probes (see tools/bench_loop.py): where the loop's CPU goes per tick
(breakdown) and the per-tick hot path's operations each alone (hot_path).
"""

from __future__ import annotations

import math
import socket
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from tools.bench_common import processes
from tools.bench_loop_runs import (
    _drain,
    _rig,
)


def breakdown(rate_hz: float, seconds: float, profile: bool = True
              ) -> tuple[dict[str, float], str]:
    """Where the loop's CPU goes, per tick: (CPU us per tick of the tick's parts, the reads
    between ticks, the clock's waiting and spinning and the rest, measured by wrapping them
    with thread_time(); cProfile's split by category from a second run, as text).

    The control job is measured on alternate ticks: on the even ones its inner parts (the
    controller step, the setpoint's build, its encode + send) are wrapped too; on the odd ones
    nothing inside the job is, so its own figure carries no probe. "Beyond" is the odd ticks'
    job less the even ticks' inner parts, each of those less one empty probe window (two
    thread_time calls back to back, timed on the same ticks, as cold as the parts).
    profile=False: no cProfile run (the text is empty)."""
    import cProfile
    import pstats

    from tools.bench_profile import describe

    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, rate_hz, Path(tmp))
        try:
            acc: dict[str, float] = {}
            state = {"in_tick": False, "clock_depth": 0, "probed": False}
            cpu = time.thread_time

            def add(key: str, v: float) -> None:
                acc[key] = acc.get(key, 0.0) + v

            def timed(name: str, fn: Any, where: str = "") -> Any:
                def wrapper(*args: Any) -> Any:
                    t0 = cpu()
                    try:
                        return fn(*args)
                    finally:
                        add((f"tick: {name}" if state["in_tick"] else f"between ticks: {name}"
                             ) if where == "both" else name, cpu() - t0)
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
                            add("between ticks: select + spin (WallClock)", cpu() - t0)
                return wrapper

            inner = {  # the control job's parts, wrapped on the even ticks only
                "setpoint": timed("control job: build setpoint", svc.fw.setpoint),
                "send": timed("control job: encode + send setpoint", svc.vehicle.send),
            }
            real_tick = svc.tick

            def tick(*args: Any) -> Any:
                s0 = cpu()  # swapping the probes in or out: charged to the probe, not the loop
                probed = state["probed"] = not state["probed"]
                real_ctl = svc.ctl._ctl if isinstance(svc.ctl, _TimedController) else svc.ctl
                if probed:
                    svc.fw.setpoint = inner["setpoint"]
                    svc.vehicle.send = inner["send"]
                    if real_ctl is not None:
                        svc.ctl = _TimedController(real_ctl, timed(
                            "control job: controller step", real_ctl.step))
                    e0 = cpu()
                    add("probe: empty window", cpu() - e0)
                else:
                    svc.fw.__dict__.pop("setpoint", None)
                    svc.vehicle.__dict__.pop("send", None)
                    svc.ctl = real_ctl
                state["in_tick"] = True
                add("probe: swaps", cpu() - s0)
                t0 = cpu()
                try:
                    return real_tick(*args)
                finally:
                    state["in_tick"] = False
                    add("tick total", cpu() - t0)
                    if isinstance(svc.ctl, _TimedController):  # a re-plan may have replaced it
                        svc.ctl = svc.ctl._ctl

            svc.read_links = timed("read_links (poll, decode, dispatch)", svc.read_links, "both")
            for e in svc.sched.entries:
                if e.task.name != "control":
                    e.fn = timed(f"tick: job {e.task.name}", e.fn)
                    continue

                def control(*args: Any, job: Any = e.fn) -> Any:  # one probe layer only
                    t0 = cpu()
                    try:
                        return job(*args)
                    finally:
                        dt = cpu() - t0
                        add("tick: job control", dt)
                        add("control job, probed ticks" if state["probed"]
                            else "control job, unprobed ticks", dt)
                e.fn = control
            svc.tick = tick
            svc.wall.wait_readable = clock_fn(svc.wall.wait_readable)
            svc.wall.sleep_until = clock_fn(svc.wall.sleep_until)
            n = round(seconds * rate_hz)
            c0 = cpu()
            svc.run(None, max_ticks=svc.counters.ticks + n)
            total = cpu() - c0
            n_probed, n_plain = (n + 1) // 2, n // 2
            parts = {k: v for k, v in acc.items() if k.startswith("tick: ")}
            out = {k: v / n * 1e6 for k, v in acc.items() if not k.startswith("probe: ")
                   and not k.startswith("control job")}
            out["tick: rest (scheduler, flush)"] = (acc["tick total"] - sum(parts.values())) / n * 1e6
            out["loop bookkeeping (stats, deadlines, phase lock)"] = (
                total - acc["tick total"] - acc.get("probe: swaps", 0.0)
                - sum(v for k, v in acc.items() if k.startswith("between ticks"))) / n * 1e6
            out["all"] = (total - acc.get("probe: swaps", 0.0)) / n * 1e6
            empty = acc.get("probe: empty window", 0.0) / max(n_probed, 1) * 1e6
            names = ("control job: controller step", "control job: build setpoint",
                     "control job: encode + send setpoint")
            for k in names:  # per probed tick, less the probe's own window
                out[k] = max(acc.get(k, 0.0) / max(n_probed, 1) * 1e6 - empty, 0.0)
            out["tick: job control"] = acc.get("control job, unprobed ticks", 0.0) / max(
                n_plain, 1) * 1e6
            out["control job with the probes inside it (probed ticks)"] = acc.get(
                "control job, probed ticks", 0.0) / max(n_probed, 1) * 1e6
            out["probe: empty thread_time window"] = empty
            out["control job beyond the controller step and the setpoint's build/encode/send"
                ] = out["tick: job control"] - sum(out[k] for k in names)
            del svc.read_links, svc.tick, svc.wall.wait_readable, svc.wall.sleep_until
            svc.fw.__dict__.pop("setpoint", None)
            svc.vehicle.__dict__.pop("send", None)
            if isinstance(svc.ctl, _TimedController):
                svc.ctl = svc.ctl._ctl
            for e in svc.sched.entries:
                e.fn = e.task.job
            text = ""
            if profile:
                prof = cProfile.Profile(time.process_time)
                prof.enable()
                svc.run(None, max_ticks=svc.counters.ticks + n)
                prof.disable()
                text = describe(pstats.Stats(prof), per=n, unit="us/tick")
        finally:
            svc.close()
            sink.close()
    return out, text


def median_parts(splits: list[dict[str, float]]) -> dict[str, float]:
    """Per-part medians of several breakdown() runs; a part missing from a run (a job that
    never ran there) counts 0 in it."""
    keys = dict.fromkeys(k for split in splits for k in split)
    return {k: statistics.median(split.get(k, 0.0) for split in splits) for k in keys}


class _TimedController:
    """The service's controller with its step timed (a compiled controller takes no new
    attributes, so it is wrapped rather than patched)."""

    def __init__(self, ctl: Any, step: Any) -> None:
        self._ctl = ctl
        self.step = step

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ctl, name)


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


