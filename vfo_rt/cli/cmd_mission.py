"""`vfo-rt mission upload|download|clear`: a minimal ground station for the mission protocol.

A `.plan` is the whole plan, as QGroundControl uploads it: its mission and its geoFence (an
empty geoFence clears the vehicle's fence); `download X.plan` writes both back. The fence goes
first; when the vehicle refuses it because its stored mission's predicted path leaves it, the
new mission goes first, and when that is refused by the stored fence too, the stored mission
is cleared first (a vehicle without a mission, never one without its new fence).

Exit status: 0 done, 1 no vehicle / transfer failed, 2 bad mission file or a mission the
vehicle would refuse (nothing was sent).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli import mission_check, mission_client
from vfo_rt.mission.fence import FenceError, build_fence
from vfo_rt.mission.files import (
    MissionFileError,
    format_wpl,
    read_plan_file,
    resolve_mission,
    write_mission_file,
)
from vfo_rt.mission.items import MissionItem

# A vehicle (and the vfo-rt service) sends to the ground station on UDP 14550 by default.
DEFAULT_URL = "udpin:127.0.0.1:14550"
_PROGRESS_MIN_ITEMS = 20  # below this a transfer is instant; don't clutter stderr
_FENCE = mav.MAV_MISSION_TYPE_FENCE
_PATH_CONFLICT = "predicted path leaves"  # the service's words when mission and fence clash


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
        items, fence = read_plan_file(resolve_mission(args.file))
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
        bad = _fence_refusal(fence, origin, items)
        if bad is not None:
            conn.close()
            _error(f"{args.file}: {bad.refusal} "
                   f"({mission_client.result_name(bad.result)}); nothing sent")
            return 2
    said = _transfer(conn, _upload_plan, items, fence, _target(args))
    if said is _FAILED:
        return 1
    extra = "" if fence is None else f" and {len(fence)} fence items"
    print(f"uploaded {len(items)} items{extra} to system {args.target_system}", file=sys.stderr)
    for text in said:
        print(f"vehicle: {text}", file=sys.stderr)
    return 0


_FAILED = object()


def _fence_refusal(fence: list[MissionItem] | None, origin: tuple[float, float] | None,
                   items: list[MissionItem]) -> FenceError | None:
    """The fence as the service builds it (the vehicle's origin, else the plan's home)."""
    if not fence:
        return None
    if origin is None and items and items[0].is_global:
        origin = (items[0].x, items[0].y)
    try:
        build_fence(fence, origin)
    except FenceError as exc:
        return exc
    return None


# vfo-rt's upload report follows the ACK once the mission's prediction is in (about 0.1 s for
# 20 way-points, 0.4 s for 500 on a slow machine); a vehicle that says nothing costs this wait.
REPORT_WAIT_S = 1.0


def _upload_plan(conn: Any, items: list[MissionItem], fence: list[MissionItem] | None,
                 target: dict[str, int]) -> list[str]:
    """Mission (and fence) to the vehicle, in the order that fits (see the module doc)."""
    def mission() -> list[str]:
        return mission_client.upload(conn, items, progress=_progress("uploading"),
                                     said_wait_s=REPORT_WAIT_S, **target)

    def geofence() -> list[str]:
        return mission_client.upload(conn, fence or [], mission_type=_FENCE, **target)

    if fence is None:
        return mission()
    try:
        return geofence() + mission()
    except mission_client.MissionTransferError as exc:
        if _PATH_CONFLICT not in exc.message or "Fence" not in exc.message:
            raise
    try:  # the stored mission leaves the new fence: the new mission first
        said = mission()
    except mission_client.MissionTransferError as exc:
        if _PATH_CONFLICT not in exc.message:
            raise
        mission_client.clear(conn, **target)
        print("the vehicle's mission and the new fence clash, and its fence and the new "
              "mission: mission cleared first", file=sys.stderr)
        return geofence() + mission()
    return said + geofence()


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
    plan = args.file is not None and str(args.file).lower().endswith(".plan")
    if plan:
        # The cruise speed a mission without DO_CHANGE_SPEED drives at, for the .plan.
        speed_mps = mission_check.read_param(
            conn, args.target_system, args.target_component, "WP_SPEED")
    got = _transfer(conn, _download_plan, plan, _target(args))
    if got is _FAILED:
        return 1
    items, fence = got
    if args.file is None:
        sys.stdout.write(format_wpl(items))
        return 0
    try:
        write_mission_file(args.file, items, speed_mps, fence)
    except (OSError, MissionFileError) as exc:
        _error(str(exc))
        return 1
    extra = f" and {len(fence)} fence items" if fence else ""
    print(f"downloaded {len(items)} items{extra} to {args.file}", file=sys.stderr)
    return 0


def _download_plan(conn: Any, with_fence: bool,
                   target: dict[str, int]) -> tuple[list[MissionItem], list[MissionItem]]:
    items = mission_client.download(conn, progress=_progress("downloading"), **target)
    fence: list[MissionItem] = []
    if with_fence:
        try:
            fence = mission_client.download(conn, mission_type=_FENCE, **target)
        except mission_client.MissionTransferError as exc:
            _error(f"no fence from the vehicle ({exc}); the .plan gets none")
    return items, fence


def cmd_clear(args: argparse.Namespace) -> int:
    conn = _connect(args)
    if conn is None:
        return 1
    mtype = _FENCE if args.fence else mav.MAV_MISSION_TYPE_MISSION
    if _transfer(conn, mission_client.clear, mission_type=mtype, **_target(args)) is _FAILED:
        return 1
    what = "fence" if args.fence else "mission"
    print(f"cleared the {what} of system {args.target_system}", file=sys.stderr)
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

    up = msub.add_parser("upload", help="send a .waypoints / .plan file (a .plan with its "
                                        "geoFence) to the vehicle")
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
        help="write here (.plan -> JSON with the fence, else QGC WPL); default: WPL to stdout",
    )
    _link_options(down)
    down.set_defaults(func=cmd_download)

    clr = msub.add_parser("clear", help="delete the vehicle's mission (or its fence)")
    clr.add_argument("--fence", action="store_true", help="delete the fence, not the mission")
    _link_options(clr)
    clr.set_defaults(func=cmd_clear)
