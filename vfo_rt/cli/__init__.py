"""The `vfo-rt` console script: one sub-command per module, registered below."""

from __future__ import annotations

import argparse
import importlib

# (module, description). Each module defines register(subparsers) that adds its sub-command(s)
# and sets `func` on the parser: func(args) -> exit status.
_COMMANDS = (
    "vfo_rt.cli.cmd_plan",  # plan, simulate
    "vfo_rt.cli.cmd_run",  # run
    "vfo_rt.cli.cmd_mission",  # mission upload / download / clear
    "vfo_rt.cli.cmd_plot",  # plot
    "vfo_rt.cli.cmd_demo",  # demo
    "vfo_rt.cli.cmd_keygen",  # keygen
    "vfo_rt.cli.cmd_evaluate",  # evaluate
)


def _version() -> str:
    from vfo_rt import __version__
    from vfo_rt.core.vfo import IMPLEMENTATION, IMPLEMENTATION_NOTE

    return f"vfo-rt {__version__} (controller: {IMPLEMENTATION}; {IMPLEMENTATION_NOTE})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vfo-rt", description="VFO way-point following controller for rovers, over MAVLink."
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # a sub-command not built yet
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130

