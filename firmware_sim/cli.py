"""The `vfo-sim` command: a simulated ArduPilot-style rover on TCP, UDP and/or serial.

Clocks: real time (default), --speedup K (K x real time), or --lockstep. In lockstep the plant
advances one ODOMETRY period only once the setpoint answering the latest ODOMETRY sample has
arrived: a SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms equals that sample's
time_usec // 1000 (samples lie on a whole-millisecond grid, so the match is exact). If none
arrives within --lockstep-timeout seconds of wall time, the sim advances anyway holding the
previous command, so with no controller connected it still moves on, slowly, and the guided
timeout (sim time) still applies. A delayed sample (--odom-delay) keeps its measurement stamp,
which the answer must carry; a tick whose sample was dropped (--odom-drop) is not waited on.
"""

from __future__ import annotations

import argparse
import signal
import sys
from contextlib import ExitStack

from firmware_sim.runner import ClockConfig, Runner
from firmware_sim.telemetry import MODE_NAMES, Home
from firmware_sim.transport import MavIO, open_serial, open_tcp_server, open_udp, parse_hostport
from firmware_sim.vehicle import Vehicle, VehicleConfig
from vfo_rt.core.sensor import OdometrySensor, SensorParams
from vfo_rt.core.sim import DiffDriveParams, DiffDrivePlant, IdealPlant  # compiled where built
from vfo_rt.io.links import Link

DEFAULT_TCP = "127.0.0.1:5760"  # where ArduPilot SITL listens
_HOME = Home()
_MODES_BY_NAME = {name: num for num, name in MODE_NAMES.items()}


def _floats(n: int):
    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers")
        try:
            return tuple(float(p) for p in parts)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def _hostport(text: str) -> tuple[str, int]:
    try:
        return parse_hostport(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Shows every option's default; none where there is none to show (unset, off flags)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        d = action.default
        if d is None or isinstance(d, bool) or d is argparse.SUPPRESS or not action.help:
            return action.help
        if isinstance(d, tuple):  # as it is typed: comma-separated
            return f"{action.help} (default: {','.join(f'{v:.10g}' for v in d)})"
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="vfo-sim",
        description="Software-in-the-loop unicycle rover speaking MAVLink 2 like ArduPilot Rover "
        "(GUIDED velocity + yaw-rate setpoints).",
        epilog=__doc__.split("\n\n", 1)[1]
        + "\nNegative values need the '=' form, e.g. --start=-1.57,0,0.",
        formatter_class=_HelpFormatter,
    )
    io = ap.add_argument_group(f"links (default: --tcp {DEFAULT_TCP} when none is given)")
    io.add_argument(
        "--tcp",
        type=_hostport,
        action="append",
        metavar="HOST:PORT",
        help="TCP server; port 0 picks a free one (repeatable)",
    )
    io.add_argument(
        "--udp",
        type=_hostport,
        action="append",
        metavar="HOST:PORT",
        help="listen on UDP, reply to every sender heard from in the last 10 s (repeatable)",
    )
    io.add_argument(
        "--udpout",
        type=_hostport,
        action="append",
        metavar="HOST:PORT",
        help="send UDP to this address (repeatable)",
    )
    io.add_argument("--serial", metavar="DEVICE", help="serial device, e.g. /dev/pts/3")
    io.add_argument("--baud", type=int, default=115200, help="serial baud rate")
    io.add_argument("--sysid", type=int, default=1, help="MAVLink system id")
    io.add_argument("--compid", type=int, default=1, help="MAVLink component id")

    pl = ap.add_argument_group("plant")
    pl.add_argument("--plant", choices=("ideal", "diffdrive"), default="ideal",
                    help="ideal unicycle, or a differential drive with wheel limits")
    pl.add_argument("--track-width", type=float, default=0.5, metavar="M",
                    help="diffdrive: distance between the wheels")
    pl.add_argument("--wheel-radius", type=float, default=0.1, metavar="M",
                    help="diffdrive: wheel radius")
    pl.add_argument(
        "--wheel-max", type=float, default=20.0, metavar="RAD/S", help="max wheel angular speed"
    )
    pl.add_argument(
        "--wheel-tau",
        type=float,
        default=0.05,
        metavar="S",
        help="wheel speed lag time constant (0 = none)",
    )
    pl.add_argument(
        "--wheel-saturation",
        choices=("scale", "clip"),
        default="scale",
        help="over the limit: scale both wheels (keeps curvature) or clip each",
    )
    pl.add_argument(
        "--accel-max",
        type=float,
        default=None,
        metavar="RAD/S2",
        help="max wheel angular acceleration (default: unlimited)",
    )
    pl.add_argument(
        "--start",
        type=_floats(3),
        default=(0.0, 0.0, 0.0),
        metavar="THETA,X,Y",
        help="initial yaw (rad) and north, east (m)",
    )
    pl.add_argument(
        "--home",
        type=_floats(3),
        metavar="LAT,LON,ALT",
        default=(_HOME.lat_deg, _HOME.lon_deg, _HOME.alt_m),
        help="home = local origin (deg, deg, m)",
    )

    od = ap.add_argument_group("odometry (seeded, repeatable)")
    od.add_argument(
        "--odom-rate",
        type=float,
        default=50.0,
        metavar="HZ",
        help="default ODOMETRY rate; its period is rounded to whole ms",
    )
    od.add_argument("--noise-pos", type=float, default=0.0, metavar="M", help="position std")
    od.add_argument("--noise-yaw", type=float, default=0.0, metavar="RAD", help="yaw std")
    od.add_argument("--odom-delay", type=int, default=0, metavar="N", help="delay in samples")
    od.add_argument("--odom-drop", type=float, default=0.0, metavar="P", help="drop probability")
    od.add_argument("--seed", type=int, default=0, help="random seed of noise and drops")

    ck = ap.add_argument_group("clock and vehicle")
    ck.add_argument("--speedup", type=float, default=1.0, metavar="K",
                    help="run K times faster than real time")
    ck.add_argument(
        "--lockstep",
        action="store_true",
        help="step only when the controller answered the latest ODOMETRY",
    )
    ck.add_argument(
        "--lockstep-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="wall-clock wait for that answer before stepping anyway",
    )
    ck.add_argument(
        "--hold-idle",
        action="store_true",
        help="lockstep: time stands still until armed in GUIDED (repeatable runs)",
    )
    ck.add_argument(
        "--physics-step-ms",
        type=int,
        default=2,
        metavar="MS",
        help="physics step when not in lockstep",
    )
    ck.add_argument(
        "--guided-timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="stop when the last setpoint is older than this (sim time)",
    )
    ck.add_argument("--mode", choices=sorted(_MODES_BY_NAME), default="HOLD", help="start mode")
    ck.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after this many sim seconds"
    )
    ck.add_argument(
        "--log-trajectory", metavar="FILE", help="CSV t,theta,x,y,u1,u2 per physics step"
    )
    ck.add_argument("--quiet", action="store_true", help="no status line on stderr")
    ck.add_argument(
        "--cpus",
        metavar="LIST",
        help="run only on these CPUs (e.g. 1 or 0-1); in lockstep, the service's CPU",
    )
    return ap


def _make_vehicle(a: argparse.Namespace) -> Vehicle:
    theta, x, y = a.start
    if a.plant == "diffdrive":
        params = DiffDriveParams(
            a.track_width,
            a.wheel_radius,
            a.wheel_max,
            a.wheel_tau,
            float("inf") if a.accel_max is None else a.accel_max,
            a.wheel_saturation,
        )
        plant = DiffDrivePlant(params, theta, x, y)
    else:
        plant = IdealPlant(theta, x, y)
    sensor = OdometrySensor(
        SensorParams(a.noise_pos, a.noise_yaw, a.odom_delay, a.odom_drop, a.seed)
    )
    if not a.odom_rate > 0:
        raise ValueError("--odom-rate must be > 0")
    cfg = VehicleConfig(
        sysid=a.sysid,
        compid=a.compid,
        mode=_MODES_BY_NAME[a.mode],
        guided_timeout_s=a.guided_timeout,
        odometry_period_ms=max(1, round(1000.0 / a.odom_rate)),
        home=Home(*a.home),
    )
    return Vehicle(cfg, plant, sensor)


def _open_links(a: argparse.Namespace, stack: ExitStack) -> list[tuple[Link, str]]:
    """Every link the options ask for, with its label; each is closed when `stack` is."""
    opened: list[tuple[Link, str]] = []
    ids = (a.sysid, a.compid)
    tcp = a.tcp or ([] if (a.udp or a.udpout or a.serial) else [parse_hostport(DEFAULT_TCP)])
    for host, port in tcp:
        opened.append(open_tcp_server(host, port, *ids))
        stack.callback(opened[-1][0].close)
    for host, port in a.udp or ():
        opened.append(open_udp(host, port, *ids))
        stack.callback(opened[-1][0].close)
    for host, port in a.udpout or ():
        opened.append(open_udp(host, port, *ids, listen=False))
        stack.callback(opened[-1][0].close)
    if a.serial:
        opened.append(open_serial(a.serial, a.baud, *ids))
        stack.callback(opened[-1][0].close)
    return opened


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    with ExitStack() as stack:
        try:
            if a.cpus:
                from vfo_rt.io.affinity import parse_cpu_list, pin_process

                pin_process(parse_cpu_list(a.cpus))
            vehicle = _make_vehicle(a)
            links = _open_links(a, stack)
            log = open(a.log_trajectory, "w") if a.log_trajectory else None
            if log is not None:
                stack.enter_context(log)
            clock = ClockConfig(
                lockstep=a.lockstep,
                speedup=a.speedup,
                lockstep_timeout_s=a.lockstep_timeout,
                physics_step_ms=a.physics_step_ms,
                duration_s=a.duration,
                hold_idle=a.hold_idle,
            )
            runner = Runner(
                vehicle,
                MavIO(link for link, _label in links),
                clock,
                log,
                None if a.quiet else sys.stderr,
            )
        except (OSError, ValueError) as exc:
            print(f"vfo-sim: {exc}", file=sys.stderr)
            return 1
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: runner.stop())
        for _link, label in links:
            verb = "talking to" if label.startswith("udpout:") else "listening on"
            print(f"vfo-sim: {verb} {label}", flush=True)
        return runner.run()


if __name__ == "__main__":
    sys.exit(main())
