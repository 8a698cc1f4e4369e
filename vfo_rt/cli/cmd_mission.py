"""`vfo-rt mission upload|download|clear`: a minimal ground station for the mission protocol.

Exit status: 0 done, 1 no vehicle / transfer failed, 2 bad mission file or a mission the
vehicle would refuse (nothing was sent).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from vfo_rt.cli import mission_check, mission_client
from vfo_rt.mission.files import (
    MissionFileError,
    format_wpl,
    read_mission_file,
    resolve_mission,
    write_mission_file,
)

# A vehicle (and the vfo-rt service) sends to the ground station on UDP 14550 by default.
DEFAULT_URL = "udpin:127.0.0.1:14550"
_PROGRESS_MIN_ITEMS = 20  # below this a transfer is instant; don't clutter stderr


def _error(text: str) -> None:
    print(f"vfo-rt mission: error: {text}", file=sys.stderr)


def _connect(args: argparse.Namespace) -> Any | None:
    try:
        conn = mission_client.connect(args.connect)
    except OSError as exc:
        _error(f"cannot open {args.connect}: {exc}")
        return None
    if mission_client.wait_heartbeat(conn, args.target_system, args.timeout) is None:
        _error(
            f"no heartbeat from system {args.target_system} on {args.connect} "
            f"within {args.timeout:g} s"
        )
        conn.close()
        return None
    return conn


def _progress(verb: str) -> mission_client.Progress:
    def show(done: int, total: int) -> None:
        if total >= _PROGRESS_MIN_ITEMS:
            end = "\n" if done == total else ""
            print(f"\r{verb} {done}/{total}", end=end, file=sys.stderr, flush=True)

    return show


def _target(args: argparse.Namespace) -> dict[str, int]:
    return {"target_system": args.target_system, "target_component": args.target_component}


def cmd_upload(args: argparse.Namespace) -> int:
    # Read and check the whole file before touching the link: a bad file sends nothing.
    try:
        items = read_mission_file(resolve_mission(args.file))
    except MissionFileError as exc:
        _error(str(exc))
        return 2
    except OSError as exc:
        _error(str(exc))
        return 2
    conn = _connect(args)
    if conn is None:
        return 1
    if not args.no_check:
        # The service's own check, with its limit and origin: refuse before sending anything.
        max_dist_m, origin = mission_check.ask_vehicle(
            conn, args.target_system, args.target_component)
        refused = mission_check.refusal(items, max_dist_m, origin)
        if refused is not None:
            conn.close()
            _error(f"{args.file}: {refused.refusal} "
                   f"({mission_client.result_name(refused.result)}); nothing sent")
            return 2
    said = _transfer(conn, mission_client.upload, items, progress=_progress("uploading"),
                     said_wait_s=0.3, **_target(args))
    if said is _FAILED:
        return 1
    print(f"uploaded {len(items)} items to system {args.target_system}", file=sys.stderr)
    for text in said:
        print(f"vehicle: {text}", file=sys.stderr)
    return 0


_FAILED = object()


def _transfer(conn: Any, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run one mission transfer on `conn` and close it; _FAILED (after saying why) on error."""
    try:
        return fn(conn, *args, **kwargs)
    except mission_client.MissionTransferError as exc:
        _error(str(exc))
        return _FAILED
    finally:
        conn.close()


def cmd_download(args: argparse.Namespace) -> int:
    conn = _connect(args)
    if conn is None:
        return 1
    speed_mps = None
    if args.file is not None and str(args.file).lower().endswith(".plan"):
        # The cruise speed a mission without DO_CHANGE_SPEED drives at, for the .plan.
        speed_mps = mission_check.read_param(
            conn, args.target_system, args.target_component, "WP_SPEED")
    items = _transfer(conn, mission_client.download, progress=_progress("downloading"),
                      **_target(args))
    if items is _FAILED:
        return 1
    if args.file is None:
        sys.stdout.write(format_wpl(items))
        return 0
    try:
        write_mission_file(args.file, items, speed_mps)
    except (OSError, MissionFileError) as exc:
        _error(str(exc))
        return 1
    print(f"downloaded {len(items)} items to {args.file}", file=sys.stderr)
    return 0


def cmd_clear(args: argparse.Namespace) -> int:
    conn = _connect(args)
    if conn is None:
        return 1
    if _transfer(conn, mission_client.clear, **_target(args)) is _FAILED:
        return 1
    print(f"cleared the mission of system {args.target_system}", file=sys.stderr)
    return 0


def _link_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        metavar="URL",
        default=DEFAULT_URL,
        help=f"pymavlink connection string (default {DEFAULT_URL})",
    )
    p.add_argument(
        "--target-system", type=int, default=1, metavar="ID", help="vehicle system id (default 1)"
    )
    p.add_argument(
        "--target-component",
        type=int,
        default=1,
        metavar="ID",
        help="vehicle component id (default 1)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="seconds to wait for the vehicle's heartbeat (default 5)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("mission", help="upload, download or clear a vehicle's mission")
    msub = m.add_subparsers(dest="mission_command", metavar="ACTION", required=True)

    up = msub.add_parser("upload", help="send a .waypoints / .plan file to the vehicle")
    up.add_argument("file", metavar="FILE", help="mission file, or a built-in name (simA, simB)")
    up.add_argument("--no-check", action="store_true",
                    help="send without checking the mission first as the vfo-rt service does "
                         "(e.g. to a vehicle that is not vfo-rt)")
    _link_options(up)
    up.set_defaults(func=cmd_upload)

    down = msub.add_parser("download", help="read the vehicle's mission")
    down.add_argument(
        "file",
        metavar="FILE",
        nargs="?",
        help="write here (.plan -> JSON, else QGC WPL); default: WPL to stdout",
    )
    _link_options(down)
    down.set_defaults(func=cmd_download)

    clr = msub.add_parser("clear", help="delete the vehicle's mission")
    _link_options(clr)
    clr.set_defaults(func=cmd_clear)
