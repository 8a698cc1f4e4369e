"""The one-command demo: simulator + service as separate processes, driven like a ground station.

`vfo-sim` and `vfo-rt run` talk real MAVLink over TCP; this process then does over UDP what an
operator's ground station would (parameters, mission upload, arm, AUTO), prints the service's
progress, and compares the run with the paper's Tables 1-4 where the mission is one of its.
Children (a vfo_rt.testing.Harness) are always stopped: on success, on errors, on Ctrl-C and
on SIGTERM. The report (the paper's figures, the table, the plots) is in demo_report.py.
"""

from __future__ import annotations

import re
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli.demo_report import PAPER, report, write_plots
from vfo_rt.core.planner import Plan
from vfo_rt.io.affinity import lockstep_cpu
from vfo_rt.mavlink import modes
from vfo_rt.mavlink.params import PAPER_PARAMS, PARAM_DEFS, ParamStore
from vfo_rt.mission.files import read_mission_file, resolve_mission
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import RouteError, RouteSettings, build_route
from vfo_rt.testing import (
    LISTENING_TCP,
    SERVICE,
    GcsError,
    GroundStation,
    Harness,
    HarnessError,
    free_port,
)

SVC = SERVICE  # the service's system / component id toward ground stations
_REACHED = re.compile(r"Reached waypoint #(\d+) at ([-\d.]+) s")
_COMPLETE = re.compile(r"Mission complete: tau_N ([-\d.]+) s")


class DemoError(RuntimeError):
    """Setup or protocol failure; the message says what to look at."""


@dataclass
class DemoConfig:
    mission: str = "simA"
    lockstep: bool = False
    speedup: float | None = None  # None: real time (or lockstep)
    gcs_urls: Sequence[str] = ()
    rate_hz: float = 100.0
    out_dir: Path = Path("vfo-demo-out")
    profile: str | None = None  # None: paper for simA/simB, decel otherwise
    timeout_s: float | None = None  # wall time for the driving phase; None: from the clock
    tlog: bool = True
    python: str = sys.executable
    pin_lockstep: bool = True  # lockstep: the sim and the service on one CPU (vfo_rt.io.affinity)

    @property
    def vehicle_clock(self) -> bool:
        return self.lockstep or self.speedup is not None


@dataclass
class Mission:
    key: str  # lower-case stem: "sima", "simb", or a file's
    items: list[MissionItem]
    plan: Plan
    start: tuple[float, float, float]  # theta, x, y in the sim's local NED frame
    sim_home: tuple[float, float, float] | None  # lat, lon, alt when the home row is global


@dataclass
class RunLog:
    """What the ground station saw."""

    reached: dict[int, float] = field(default_factory=dict)  # seq -> time s (service's clock)
    reached_msgs: list[int] = field(default_factory=list)  # MISSION_ITEM_REACHED seqs
    tau_n: float | None = None
    complete: bool = False
    ended_in_hold: bool = False
    texts: list[str] = field(default_factory=list)
    auto_wall_s: float = 0.0
    done_wall_s: float = 0.0
    final_pose: tuple[float, float, float] | None = None  # theta, x, y from telemetry at the end


# --- the mission -----------------------------------------------------------------------------


def route_settings() -> RouteSettings:
    """The service's defaults (it runs with --no-state), so the local plan is the service's."""
    p = ParamStore().get
    return RouteSettings(kp=float(p("VFO_KP")), eta=float(p("VFO_ETA")),
                         u2_mps=float(p("WP_SPEED")), eps_m=float(p("WP_RADIUS")))


def load_mission(name: str) -> Mission:
    path = resolve_mission(name)
    items = read_mission_file(path)
    if not items:
        raise DemoError(f"{path}: empty mission")
    home = items[0]
    sim_home = None
    if home.is_global and (abs(home.x) > 1e-9 or abs(home.y) > 1e-9):
        # Global mission: the sim's local origin is put at the home row, the rover starts there.
        sim_home = (home.x, home.y, home.z)
        start = (0.0, 0.0, 0.0)
    elif home.is_global:
        start = (0.0, 0.0, 0.0)
    else:
        start = (0.0, home.x, home.y)
    try:
        route = build_route(items, route_settings(), start_xy=(start[1], start[2]))
    except RouteError as exc:
        raise DemoError(f"{path}: {exc}") from None
    if route.plan is None:
        raise DemoError(f"{path}: the mission has no way-points")
    return Mission(Path(path).stem.lower(), items, route.plan, start, sim_home)


# --- processes -------------------------------------------------------------------------------


def sim_argv(cfg: DemoConfig, m: Mission) -> list[str]:
    th, x, y = m.start
    argv = [cfg.python, "-m", "firmware_sim", "--tcp", "127.0.0.1:0", f"--start={th},{x},{y}",
            f"--odom-rate={cfg.rate_hz:g}", "--quiet"]
    if m.sim_home is not None:
        argv.append("--home={},{},{}".format(*m.sim_home))
    if cfg.lockstep:
        argv.append("--lockstep")
    elif cfg.speedup is not None:
        argv.append(f"--speedup={cfg.speedup:g}")
    return argv + pin_argv(cfg)


def pin_cpu(cfg: DemoConfig) -> int | None:
    """The CPU for both children in lockstep: they take turns, so one CPU serves both and each
    hand-over is a local switch rather than a cross-CPU wake-up (~1.2x faster here)."""
    return lockstep_cpu() if cfg.lockstep and cfg.pin_lockstep else None


def pin_argv(cfg: DemoConfig) -> list[str]:
    cpu = pin_cpu(cfg)
    return [] if cpu is None else [f"--cpus={cpu}"]


def service_argv(cfg: DemoConfig, sim_port: int, gcs_port: int) -> list[str]:
    argv = [cfg.python, "-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{sim_port}",
            "--gcs", f"udpin:127.0.0.1:{gcs_port}"]
    for url in cfg.gcs_urls:
        argv += ["--gcs", url]
    argv += ["--clock", "vehicle" if cfg.vehicle_clock else "wall", f"--rate-hz={cfg.rate_hz:g}",
             "--no-state", "--control-log", str(cfg.out_dir / "control.jsonl")]
    if cfg.tlog:
        argv += ["--tlog", str(cfg.out_dir / "run.tlog")]
    return argv + pin_argv(cfg)


# --- the ground station ----------------------------------------------------------------------


def ground_station(port: int, children: Harness) -> GroundStation:
    """The operator: heartbeats at 1 Hz from every wait, hears only the service, and a dead
    child ends any wait (HarnessError) rather than its timeout."""
    return GroundStation(port, 255, 190, heartbeat_period_s=1.0, only_from=SVC, harness=children,
                         poll_s=0.1, command_timeout_s=1.0, param_timeout_s=1.0, param_tries=3)


def _result(ack: Any) -> int | None:
    return None if ack is None else int(ack.result)


# --- the run ---------------------------------------------------------------------------------


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends the demo like Ctrl-C does, through the same clean-up."""
    def on_term(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def default_timeout_s(cfg: DemoConfig, plan: Plan) -> float:
    if cfg.timeout_s is not None:
        return cfg.timeout_s
    if cfg.lockstep:
        return 120.0
    # The bounds (44) are loose (about 2.5x the paper's times): generous but finite.
    bound = plan.predicted_duration_s or 300.0
    return 30.0 + 1.5 * bound / (cfg.speedup or 1.0)


def final_pose(gcs: GroundStation, timeout_s: float = 1.0) -> tuple[float, float, float] | None:
    """The pose the service reports once stopped: the next LOCAL_POSITION_NED and ATTITUDE.
    (The control log ends one tick early: the completing tick is not driving any more.)"""
    got: dict[str, Any] = {}

    def both(m: Any) -> bool:
        if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE"):
            got[m.get_type()] = m
        return len(got) == 2

    if gcs.recv(None, timeout_s, both) is None:
        return None
    return float(got["ATTITUDE"].yaw), float(got["LOCAL_POSITION_NED"].x), \
        float(got["LOCAL_POSITION_NED"].y)


def _last_text(log: RunLog) -> str:
    return log.texts[-1] if log.texts else "no reason given"


def drive(gcs: GroundStation, m: Mission, cfg: DemoConfig, log: RunLog,
          say: Callable[[str], None]) -> None:
    """Parameters, mission, arm, AUTO; then follow the mission until it ends or times out."""
    t_wall0 = time.monotonic()

    def on_message(msg: Any) -> None:
        t = msg.get_type()
        if t == "STATUSTEXT":
            text = str(msg.text)
            log.texts.append(text)
            say(f"  [{time.monotonic() - t_wall0:6.1f} s wall] service: {text}")
            if (r := _REACHED.search(text)) is not None:
                log.reached.setdefault(int(r.group(1)), float(r.group(2)))
            elif (c := _COMPLETE.search(text)) is not None:
                log.tau_n = float(c.group(1))
                log.complete = True
        elif t == "MISSION_ITEM_REACHED" and msg.seq not in log.reached_msgs:
            log.reached_msgs.append(int(msg.seq))

    gcs.on_message = on_message
    if gcs.recv(["HEARTBEAT"], 20.0) is None:
        raise DemoError("no HEARTBEAT from the service within 20 s; see service.log")
    say("service is up")
    profile = cfg.profile or ("paper" if m.key in PAPER else "decel")
    # The paper's runs need the paper's setting (its profile and final stage, limits off); the
    # service's defaults are the practical ones.
    setting = dict(PAPER_PARAMS) if profile == "paper" else {"VFO_PROFILE": 1}
    types = {d.name: d.mav_type for d in PARAM_DEFS}
    try:
        for name, value in setting.items():
            gcs.ensure_param(name, float(value), types[name])
    except GcsError as exc:
        raise DemoError(str(exc)) from None
    say(f"VFO_PROFILE = {profile}" + (" (the paper's setting: limits off, open-loop final stage)"
                                       if profile == "paper" else ""))

    from vfo_rt.cli.mission_client import MissionTransferError

    try:
        gcs.upload(m.items)
    except MissionTransferError as exc:
        raise DemoError(f"mission upload failed: {exc}") from None
    say(f"mission uploaded: {len(m.items)} items, {m.plan.n} way-points")

    deadline = time.monotonic() + 15.0  # arming is refused until the service has odometry
    while True:
        res = _result(gcs.arm())
        if res == mav.MAV_RESULT_ACCEPTED:
            break
        if time.monotonic() > deadline:
            raise DemoError(f"arming refused (result {res}): {_last_text(log)}")
        gcs.recv(None, 0.3)
    say("armed")
    res = _result(gcs.set_mode(modes.AUTO))
    if res != mav.MAV_RESULT_ACCEPTED:
        raise DemoError(f"mode AUTO refused (result {res}): {_last_text(log)}")
    log.auto_wall_s = time.monotonic()
    say("mode AUTO: driving")

    saw_auto = False
    end = log.auto_wall_s + default_timeout_s(cfg, m.plan)
    while not log.complete:
        left = end - time.monotonic()
        if left <= 0:
            raise DemoError(f"mission not complete after {end - log.auto_wall_s:.0f} s wall")
        msg = gcs.recv(None, left)
        if msg is not None and msg.get_type() == "HEARTBEAT":
            if msg.custom_mode == modes.AUTO:
                saw_auto = True
            elif msg.custom_mode == modes.HOLD and saw_auto:
                log.ended_in_hold = True
                break
    log.done_wall_s = time.monotonic()
    if log.complete:
        log.final_pose = final_pose(gcs)
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, timeout=0.5)


def run_demo(cfg: DemoConfig, say: Callable[[str], None] = print) -> int:
    """0 when the mission completed, 1 when it did not, 2 for a mission that can't be run."""
    try:
        m = load_mission(cfg.mission)
    except (OSError, ValueError, DemoError) as exc:
        say(f"vfo-rt demo: {exc}")
        return 2
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("control.jsonl", "run.tlog"):  # the service appends to its control log
        (out / stale).unlink(missing_ok=True)
    clock = ("lockstep" if cfg.lockstep else f"{cfg.speedup:g}x" if cfg.speedup is not None
             else "real time")
    if (cpu := pin_cpu(cfg)) is not None:
        clock += f" (sim and service on CPU {cpu})"
    say(f"demo: mission {cfg.mission} ({m.plan.n} way-points), start pose theta "
        f"{m.start[0]:g}, x {m.start[1]:g}, y {m.start[2]:g}; {cfg.rate_hz:g} Hz, {clock}; "
        f"output in {out}")
    children = Harness(log_dir=out, die_with_parent=True)
    gcs: GroundStation | None = None
    log = RunLog()
    t0 = time.monotonic()
    try:
        with _sigterm_as_interrupt():
            sim = children.start(sim_argv(cfg, m), name="vfo-sim", log=out / "sim.log",
                                 python=False)
            port = int(children.wait_for(sim, LISTENING_TCP, 15.0).group(1))
            gport = free_port()
            svc = children.start(service_argv(cfg, port, gport), name="vfo-rt run",
                                 log=out / "service.log", python=False)
            say(f"vfo-sim pid {sim.pid} on tcp:127.0.0.1:{port}; vfo-rt run pid {svc.pid}, "
                f"ground station udp:127.0.0.1:{gport}")
            gcs = ground_station(gport, children)
            drive(gcs, m, cfg, log, say)
    except (DemoError, HarnessError) as exc:
        say(f"vfo-rt demo: {exc}")
    except KeyboardInterrupt:
        say("vfo-rt demo: interrupted; stopping vfo-sim and vfo-rt run")
        raise
    finally:
        if gcs is not None:
            gcs.close()
        children.close()  # also flushes the service's control log, read below
    say(f"processes stopped ({time.monotonic() - t0:.1f} s in all)")

    from vfo_rt.cli.plots import load_control_log, relative_time

    try:
        trace = relative_time(load_control_log(out / "control.jsonl"))
    except (OSError, ValueError) as exc:
        say(f"no control log: {exc}")
        trace = {}
    report(m, log, trace, say)
    if trace.get("t"):
        write_plots(m, trace, out, say)
    if not log.complete:
        say("mission NOT complete" + (" (service back in HOLD)" if log.ended_in_hold else ""))
        return 1
    return 0
