"""`vfo-rt plot`: figures from a run's control log (.jsonl / .csv) or a .tlog."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vfo_rt.cli.cmd_plan import add_axes_option, add_method_options, load_route, north_up
from vfo_rt.core.planner import Plan, VfoInputError
from vfo_rt.mission.files import MissionFileError
from vfo_rt.mission.route import RouteError

_CONTROL_SUFFIXES = (".jsonl", ".json", ".csv", ".ndjson")


def is_tlog(path: Path) -> bool:
    """By suffix, else by content: control logs are text starting with '{' or a CSV header."""
    suffix = path.suffix.lower()
    if suffix == ".tlog":
        return True
    if suffix in _CONTROL_SUFFIXES:
        return False
    with open(path, "rb") as f:
        head = f.read(256).lstrip()
    return not (head.startswith(b"{") or head.startswith(b"t,") or head.startswith(b'"t"'))


def load_trace(path: Path, whole: bool = False) -> dict[str, list]:
    """The log's samples; of a .tlog only those while armed unless `whole`."""
    from vfo_rt.cli import plots

    if is_tlog(path):
        return plots.trace_from_tlog(path, armed_only=not whole)
    return plots.relative_time(plots.load_control_log(path))


def _plan(args: argparse.Namespace) -> tuple[Plan | None, bool]:
    """The mission's plan (None without --mission) and whether to draw it north-up."""
    if not args.mission:
        return None, args.axes == "north-up"
    route, _start = load_route(args)
    return route.plan, north_up(args.axes, route)


def cmd_plot(args: argparse.Namespace) -> int:
    from vfo_rt.cli import plots
    from vfo_rt.core.controller import LIMIT_NAMES

    log = Path(args.log)
    try:
        plan, up = _plan(args)
        trace = load_trace(log, args.whole_log)
    except (OSError, ValueError, MissionFileError, RouteError, VfoInputError) as exc:
        print(f"vfo-rt plot: {exc}", file=sys.stderr)
        return 2
    if not trace.get("t"):
        print(f"vfo-rt plot: {log}: no pose samples", file=sys.stderr)
        return 1
    out = Path(args.output) if args.output else log.with_suffix(".png")
    try:
        if args.split:
            stem = out.with_suffix("")
            written = [Path(f"{stem}_path.png")]
            plots.plot_path(plan, trace, written[0], north_up=up)
            if plan is not None or trace.get("theta_a") or trace.get("e_norm"):
                written.append(Path(f"{stem}_errors.png"))
                plots.plot_errors(plan, trace, written[-1])
            if trace.get("u1"):
                written.append(Path(f"{stem}_inputs.png"))
                plots.plot_inputs(trace, written[-1], LIMIT_NAMES)
        else:
            plots.plot_run(plan, trace, out, limit_names=LIMIT_NAMES, north_up=up)
            written = [out]
    except plots.PlotError as exc:
        print(f"vfo-rt plot: {exc}", file=sys.stderr)
        return 1
    t = trace["t"]
    part = "" if args.whole_log or not is_tlog(log) else " while armed"
    print(f"{log}: {len(t)} samples over {t[-1] - t[0]:.2f} s{part}")
    for p in written:
        print(f"wrote {p}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plot", help="draw a run's path, errors and inputs (needs matplotlib)",
        description="Figures in the style of the paper's Figs. 4-7 from the service's "
                    "--control-log (JSON lines or CSV) or a --tlog. With --mission the planned "
                    "way-points and orientations are drawn and the posture errors computed. A "
                    ".tlog is trimmed to the time the vehicle was armed (--whole-log keeps it "
                    "all).")
    p.add_argument("log", help="control log (.jsonl/.csv) or telemetry log (.tlog)")
    p.add_argument("-o", "--output", metavar="PNG", help="output (default: LOG with .png)")
    p.add_argument("--mission", metavar="FILE", help="mission file, or simA / simB")
    p.add_argument("--split", action="store_true",
                   help="separate OUT_path.png, OUT_errors.png, OUT_inputs.png")
    p.add_argument("--whole-log", action="store_true",
                   help="plot all of a .tlog (default: only while the vehicle was armed)")
    add_axes_option(p)
    add_method_options(p)
    p.set_defaults(func=cmd_plot)
