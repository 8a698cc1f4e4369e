"""End to end in lockstep: SimA through the real vfo-sim and vfo-rt processes over MAVLink.

vfo-sim --lockstep steps its plant one ODOMETRY period (20 ms) only once the setpoint answering
the last sample came back, so the run goes as fast as the round trip sim -> service -> sim
allows. Speed = simulated time from AUTO to the last way-point (tau_N, from the service's
STATUSTEXT) over the wall time between our AUTO command's ACK and that STATUSTEXT.
Baseline: simulate() in this process at the same 50 Hz, no MAVLink.

With profile=True both processes also run under cProfile (a separate, slower run) and the
notes say where their wall time goes.
"""

from __future__ import annotations

import pstats
import signal
import tempfile
import time
from pathlib import Path

from tools.bench_ab_run import process_cpu_ns
from tools.bench_common import (
    BenchConfig,
    Result,
    Row,
    at_least,
    median,
    processes,
    sima_items,
    start_sim,
)
from tools.bench_profile import describe
from vfo_rt.mavlink import modes
from vfo_rt.testing import GroundStation, Harness, start_service

RATE_HZ = 50.0


def _cpu_s(pid: int) -> tuple[float, float]:
    """(utime, stime) of a process, s."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tck = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tck, int(fields[12]) / tck


def _ctx_switches(pid: int) -> int:
    n = 0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.endswith("ctxt_switches:") or "ctxt_switches:" in line:
            n += int(line.split()[1])
    return n


def fly_sima(procs: Harness, profile_dir: Path | None = None, cpu: int | None = None,
             tool: str = "tools.bench_profile") -> dict[str, float]:
    """One lockstep SimA flight; returns speed and per-process CPU. cpu: run both processes
    there (--cpus), as `vfo-rt demo --lockstep` does. profile_dir: both run under `tool`
    (tools.bench_profile: cProfile; tools.bench_split: thread_time per phase), which writes
    sim.prof and svc.prof there."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    def prof(name: str) -> list[str]:
        return ["-m", tool, str(profile_dir / name)] if profile_dir else []

    pin = [] if cpu is None else [f"--cpus={cpu}"]
    sim, port = start_sim(procs, "--lockstep", f"--odom-rate={RATE_HZ:g}", *pin,
                          prefix=prof("sim.prof"))
    svc, gport = start_service(procs, port, "--clock", "vehicle", "--rate-hz", f"{RATE_HZ:g}",
                               "--no-state", *pin, prefix=prof("svc.prof"))
    # The service answers only ground stations it has heard from, so this one beats at 1 Hz as
    # `vfo-rt demo` does (a message a second, nothing beside a flight's 2000 steps); a 10 ms
    # poll, since the wall time is taken when a STATUSTEXT arrives
    gcs = GroundStation(gport, heartbeat_period_s=1.0, poll_s=0.01)
    try:
        gcs.wait_heartbeat(20.0)
        gcs.ensure_param("VFO_PROFILE", 0)  # the paper's speed profile (45), as simulate() uses
        gcs.upload(sima_items(), progress=None)
        gcs.require(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        cpu0 = {"sim": _cpu_s(sim.pid), "svc": _cpu_s(svc.pid)}
        run0 = {"sim": process_cpu_ns(sim.pid), "svc": process_cpu_ns(svc.pid)}
        ctx0 = {"sim": _ctx_switches(sim.pid), "svc": _ctx_switches(svc.pid)}
        if profile_dir:
            for p in (sim, svc):
                p.send_signal(signal.SIGUSR1)  # tools.bench_profile: start profiling
        gcs.require(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.AUTO)
        t0 = time.monotonic()
        n_wp = sum(1 for it in sima_items() if it.seq > 0)
        t1, m = gcs.expect_text(rf"Reached waypoint #{n_wp} at ([\d.]+) s", timeout=120.0)
        wall = t1 - t0
        if profile_dir:
            for p in (sim, svc):
                p.send_signal(signal.SIGUSR1)  # stop profiling
        cpu = {k: tuple(b - a for a, b in zip(cpu0[k], _cpu_s(p.pid)))
               for k, p in (("sim", sim), ("svc", svc))}
        ctx = {k: _ctx_switches(p.pid) - ctx0[k] for k, p in (("sim", sim), ("svc", svc))}
        run = {k: (process_cpu_ns(p.pid) - run0[k]) * 1e-9 for k, p in (("sim", sim), ("svc", svc))}
        sim_s = float(m.group(1))
    finally:
        gcs.close()
        procs.stop(svc)
        procs.stop(sim)
    return {"speed": sim_s / wall, "sim_s": sim_s, "wall_s": wall, "sim_cpu_s": sum(cpu["sim"]),
            "svc_cpu_s": sum(cpu["svc"]), "sim_sys_s": cpu["sim"][1], "svc_sys_s": cpu["svc"][1],
            "steps": sim_s * RATE_HZ, "sim_ctx": ctx["sim"], "svc_ctx": ctx["svc"],
            "sim_run_s": run["sim"], "svc_run_s": run["svc"]}


def split_text(path: Path, steps: float) -> str:
    """tools.bench_split's output as 'phase us' pairs, largest first, the wrappers' own cost
    taken out (each wrapped call charged its calibrated overhead)."""
    import json

    d = json.loads(path.read_text())
    ov = d["wrapper_overhead_s"]
    parts = sorted(((k, max(0.0, t - c * ov) / steps * 1e6) for k, (t, c) in d["phases"].items()
                    if c), key=lambda kv: -kv[1])
    total = d["process_cpu_s"] / steps * 1e6
    calls = sum(c for _t, c in d["phases"].values()) / steps
    shown = ", ".join(f"{k} {v:.1f}" for k, v in parts if v >= 0.5)
    return (f"{shown}; process {total:.1f} us/step incl. {calls:.0f} wrapped calls x "
            f"{ov * 1e6:.2f} us")


def mavlink_costs_us(repeat: int = 5, number: int = 2000) -> dict[str, float]:
    """pymavlink's CPU per hot message in this process, us (median of `repeat`): each lockstep
    step the simulator encodes an ODOMETRY and decodes a SET_POSITION_TARGET_LOCAL_NED, and the
    service the other way round. The messages come from the simulator's and the service's own
    builders."""
    import timeit

    from pymavlink.dialects.v20 import ardupilotmega as mav

    from firmware_sim.telemetry import odometry
    from vfo_rt.core.sensor import Sample
    from vfo_rt.mavlink.firmware_side import FirmwareSide

    tx = mav.MAVLink(None, 1, 1)
    rx = mav.MAVLink(None, 1, 191)
    rx.robust_parsing = True
    sample, fw = Sample(123456, 0.3, 1.0, 2.0, 0.4, 0.1), FirmwareSide(1)
    out = {}
    for name, make in (("ODOMETRY", lambda: odometry(sample).pack(tx)),
                       ("SET_POSITION_TARGET_LOCAL_NED",
                        lambda: fw.setpoint(0.1, 0.4, 123456).pack(tx))):
        frame = bytes(make())
        out[f"encode {name}"] = median(timeit.repeat(make, number=number, repeat=repeat)
                                       ) / number * 1e6
        out[f"decode {name}"] = median(timeit.repeat(lambda f=frame: rx.parse_buffer(f),
                                                     number=number, repeat=repeat)) / number * 1e6
    return out


def _median_flight(flights: list[dict[str, float]]) -> dict[str, float]:
    return sorted(flights, key=lambda f: f["speed"])[len(flights) // 2]


def _flight_note(label: str, flights: list[dict[str, float]]) -> str:
    f = _median_flight(flights)
    n = f["steps"]
    each = ", ".join(f"{g['speed']:.0f}x" for g in flights)
    return (f"{label}: median of {len(flights)} ({each}); {f['sim_s']:.2f} sim s in {f['wall_s']:.2f} wall s = "
            f"{f['wall_s'] / n * 1e3:.3f} ms per 20 ms step; CPU per step (schedstat, exact): "
            f"sim {f['sim_run_s'] / n * 1e6:.1f} us, service {f['svc_run_s'] / n * 1e6:.1f} us; "
            f"of it in the kernel (10 ms ticks, rough): sim {f['sim_sys_s'] / n * 1e3:.3f} ms, "
            f"service {f['svc_sys_s'] / n * 1e3:.3f} ms; context "
            f"switches per step: sim {f['sim_ctx'] / n:.1f}, service {f['svc_ctx'] / n:.1f}")


def bench_lockstep(cfg: BenchConfig) -> Result:
    """Headline: both processes on one CPU, as `vfo-rt demo --lockstep` runs them; what-if: the
    OS placing them (flights alternate, so both see the same machine)."""
    from tools.bench_control import sima_sim_speed
    from tools.bench_floor import exchange
    from vfo_rt.io import affinity
    from vfo_rt.io.affinity import lockstep_cpu

    # Five interleaved pairs: a flight is 0.3 s of wall time, so one hiccup of the VM moves it
    # by several per cent; the median of five is steadier than that of three.
    runs = 1 if cfg.quick else 5
    n_x = 2000 if cfg.tiny else (5000 if cfg.quick else 20000)
    cpu = lockstep_cpu()
    one = ("-", "-") if cpu is None else (str(cpu), str(cpu))
    two = sorted(affinity.allowed_cpus() or ())[-2:]
    pinned: list[dict[str, float]] = []
    free: list[dict[str, float]] = []
    floor: list[dict[str, float]] = []
    floor2: list[dict[str, float]] = []
    for _ in range(runs):  # interleaved, so the floor and the flights see the same machine
        floor.append(exchange(n_x, cpus=one))
        with processes() as procs:
            pinned.append(fly_sima(procs, cpu=cpu))
        if cpu is not None:
            with processes() as procs:
                free.append(fly_sima(procs))
        if len(two) == 2:
            floor2.append(exchange(n_x, cpus=(str(two[0]), str(two[1]))))
    speed = median([f["speed"] for f in pinned])
    base = median([sima_sim_speed(RATE_HZ)[0] for _ in range(3)])
    fl = sorted(floor, key=lambda f: f["per_s"])[len(floor) // 2]
    fl_x = fl["per_s"] / RATE_HZ
    where = "one CPU, as vfo-rt demo" if cpu is not None else "one CPU here"
    res = Result([
        Row("floor: bare pymavlink ODOMETRY -> SET_POSITION_TARGET_LOCAL_NED exchange, two "
            "processes on one CPU, exchanges/s", fl["per_s"], "/s"),
        Row("floor: the same exchange as x real time at 50 Hz", fl_x, "x"),
        Row(f"lockstep SimA 50 Hz via vfo-sim + vfo-rt ({where}), sim s per wall s",
            speed, "x", base, "in-process simulate()", at_least(50.0, ">= 50x")),
        Row("lockstep / floor (same CPU placement, same run)", speed / fl_x, "%",
            target=at_least(0.6, ">= 60 %"), scale=100.0),
    ])
    if free:
        res.rows.append(Row("what-if: lockstep with the OS placing the two processes",
                            median([f["speed"] for f in free]), "x", speed, "on one CPU"))
    if floor2:
        f2 = sorted(floor2, key=lambda f: f["per_s"])[len(floor2) // 2]
        res.rows.append(Row(f"what-if: floor across two CPUs ({two[0]} and {two[1]}), x real "
                            "time at 50 Hz", f2["per_s"] / RATE_HZ, "x", fl_x, "one CPU"))
    res.notes.append(
        f"floor (tools.bench_floor, {n_x} exchanges after 500 warm-up, median of {len(floor)}: "
        + ", ".join(f"{f['per_s']:.0f}/s" for f in floor) + f"): {fl['wall_us']:.1f} us wall "
        f"per exchange; CPU per exchange: ODOMETRY side {fl['a_cpu_us']:.1f} us, answering "
        f"side {fl['b_cpu_us']:.1f} us" + ("; across two CPUs " + ", ".join(
            f"{f['per_s']:.0f}/s" for f in floor2) if floor2 else ""))
    res.notes.append(_flight_note(f"lockstep on CPU {cpu}" if cpu is not None else "lockstep",
                                  pinned))
    if free:
        res.notes.append(_flight_note("lockstep placed by the OS", free))
    costs = mavlink_costs_us()
    f = _median_flight(pinned)
    svc_us = f["svc_run_s"] / f["steps"] * 1e6
    sim_us = f["sim_run_s"] / f["steps"] * 1e6
    svc_mav = costs["decode ODOMETRY"] + costs["encode SET_POSITION_TARGET_LOCAL_NED"]
    sim_mav = costs["encode ODOMETRY"] + costs["decode SET_POSITION_TARGET_LOCAL_NED"]
    res.notes.append(
        "lockstep: pymavlink per message in this process, us: " + ", ".join(
            f"{k} {v:.1f}" for k, v in costs.items()) + f"; so MAVLink coding is at least "
        f"{svc_mav:.0f} of the service's {svc_us:.0f} us per step and {sim_mav:.0f} of the "
        f"simulator's {sim_us:.0f} us (plus the 10 Hz pose messages)")
    if not cfg.quick:
        with processes() as procs, tempfile.TemporaryDirectory() as tmp:
            sf = fly_sima(procs, Path(tmp), cpu=cpu, tool="tools.bench_split")
            for name, who in (("svc", "vfo-rt"), ("sim", "vfo-sim")):
                res.notes.append(f"lockstep CPU split of {who}, us per step (thread_time per "
                                 f"phase, tools.bench_split; {sf['speed']:.0f}x while split): "
                                 + split_text(Path(tmp) / f"{name}.prof", sf["steps"]))
        with processes() as procs, tempfile.TemporaryDirectory() as tmp:
            pf = fly_sima(procs, Path(tmp), cpu=cpu)
            for name, who in (("svc", "vfo-rt"), ("sim", "vfo-sim")):
                st = pstats.Stats(str(Path(tmp) / f"{name}.prof"))
                parts = describe(st, per=pf["steps"], unit="us/step")
                res.notes.append(f"lockstep CPU profile of {who} (cProfile, {pf['speed']:.1f}x "
                                 f"while profiled; it inflates many small calls, so decode's "
                                 f"share reads high): {parts}")
    return res
