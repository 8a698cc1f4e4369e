"""`vfo-rt demo`: simulator + service + a scripted ground station, one command."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from vfo_rt.core.controller import PROFILES


def _speedup(text: str) -> float:
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(k) and 0.1 <= k <= 1000.0):
        raise argparse.ArgumentTypeError("speed-up must be in [0.1, 1000]")
    return k


def cmd_demo(args: argparse.Namespace) -> int:
    from vfo_rt.cli.demo import DemoConfig, run_demo

    if not 10.0 <= args.rate_hz <= 500.0:
        print("vfo-rt demo: --rate-hz must be in 10..500")
        return 2
    cfg = DemoConfig(mission=args.mission, lockstep=args.lockstep, speedup=args.speedup,
                     gcs_urls=tuple(args.gcs or ()), rate_hz=args.rate_hz, out_dir=args.out,
                     profile=args.profile, timeout_s=args.timeout, tlog=not args.no_tlog,
                     pin_lockstep=not args.no_pin)
    return run_demo(cfg, lambda s: print(s, flush=True))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="run a mission on the simulator end to end, over MAVLink",
        description="Start vfo-sim and the service as separate processes, set parameters, "
                    "upload the mission, arm and switch to AUTO as a ground station would, "
                    "print progress and a table against the paper's results, and write "
                    "path/errors/inputs plots. Exit 0 when the mission completed.")
    p.add_argument("--mission", default="simA", help="simA, simB or a mission file (simA)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true",
                       help="the sim steps once per answered sample: as fast as the loop goes")
    clock.add_argument("--speedup", type=_speedup, default=None, metavar="K",
                       help="simulated time runs K x real time")
    p.add_argument("--gcs", action="append", metavar="URL",
                   help="extra ground-station link for the service, e.g. udpout:127.0.0.1:14550 "
                        "to watch in QGroundControl (repeatable)")
    p.add_argument("--rate-hz", type=float, default=100.0, help="control rate, Hz (100)")
    p.add_argument("--out", type=Path, default=Path("vfo-demo-out"),
                   help="directory for logs and plots (./vfo-demo-out)")
    p.add_argument("--profile", choices=PROFILES, default=None,
                   help="speed profile (default: paper for simA/simB, decel otherwise)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up after this much wall time driving (default: 120 s in "
                        "lockstep, else from the mission's time bound)")
    p.add_argument("--no-tlog", action="store_true", help="do not record OUT/run.tlog")
    p.add_argument("--no-pin", action="store_true",
                   help="lockstep: let the OS place the simulator and the service (by default "
                        "both run on one CPU, which is faster: they take turns)")
    p.set_defaults(func=cmd_demo)
