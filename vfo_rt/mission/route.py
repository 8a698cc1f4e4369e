"""What a mission means to the method: MissionItem rows -> way-points for the planner.

Row 0 is home. NAV_WAYPOINT rows (local NED, or global frames converted about the origin) are
the way-points: param2 = acceptance radius eps_i (0 -> the default), param4 on the last one =
final yaw in degrees (NaN -> the direction of the last segment). DO_SET_REVERSE sets the
direction of the way-points after it, DO_CHANGE_SPEED the cruise speed of what follows. Any
other command or frame is refused with the MAV_MISSION_RESULT a ground station understands.

`check_mission` is the one validation every entry point runs (file tools, the upload tool, the
planner and, through `build_route`, the service's mission server), so they refuse alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import latlon_to_ned, valid_origin
from vfo_rt.core.planner import Plan, VfoInputError, Waypoint, plan
from vfo_rt.mission.items import GLOBAL_FRAMES, LOCAL_FRAMES, MissionItem

CMD_WAYPOINT = mav.MAV_CMD_NAV_WAYPOINT
CMD_REVERSE = mav.MAV_CMD_DO_SET_REVERSE
CMD_SPEED = mav.MAV_CMD_DO_CHANGE_SPEED
SUPPORTED_COMMANDS = (CMD_WAYPOINT, CMD_SPEED, CMD_REVERSE)
# Farthest a way-point may be from home: the default of the VFO_MAX_DIST parameter.
MAX_DIST_DEFAULT_M = 5000.0


class RouteError(ValueError):
    """A mission the method can't take: `result` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, seq: int | None, result: int, message: str) -> None:
        self.seq = seq
        self.result = result
        self.message = message
        super().__init__(message if seq is None else f"item {seq}: {message}")

    @property
    def refusal(self) -> str:
        """The words every tool uses to refuse this mission (the service's STATUSTEXT)."""
        return rejection_text(str(self))


def rejection_text(detail: str) -> str:
    """"Mission rejected: item 2: ...": one wording for the service and the local tools."""
    return f"Mission rejected: {detail}"


@dataclass(frozen=True, slots=True)
class RouteSettings:
    kp: float = 5.0
    eta: float = 3.5
    u2_mps: float = 0.4  # cruise speed until a DO_CHANGE_SPEED
    eps_m: float = 0.1  # acceptance radius where param2 is 0 (WP_RADIUS)
    max_dist_m: float = MAX_DIST_DEFAULT_M  # way-points farther from home are refused


@dataclass(frozen=True, slots=True)
class Route:
    """A mission turned into a plan; `plan` is None for an empty mission (home row only)."""

    items: tuple[MissionItem, ...]
    plan: Plan | None
    final_yaw_given: bool

    @property
    def n_waypoints(self) -> int:
        return 0 if self.plan is None else self.plan.n

    def segment_of_seq(self, seq: int) -> int | None:
        """The way-point index (1..N) a mission seq selects: the first way-point at or after it."""
        if self.plan is None:
            return None
        for i, w in enumerate(self.plan.waypoints, start=1):
            if w.seq >= seq:
                return i
        return None


def _finite(v: float) -> bool:
    return math.isfinite(v)


def command_name(cmd: int) -> str:
    """`MAV_CMD_NAV_LOITER_TIME (19)`: the MAV_CMD enum name and number."""
    entry = mav.enums["MAV_CMD"].get(cmd)
    return f"{entry.name} ({cmd})" if entry is not None and entry.name else f"unknown MAV_CMD {cmd}"


def _distance_text(d_m: float) -> str:
    return f"{d_m / 1000.0:.1f} km" if d_m >= 1000.0 else f"{d_m:.0f} m"


def _walk(
    items: Sequence[MissionItem],
    settings: RouteSettings,
    origin_latlon: tuple[float, float] | None,
) -> tuple[list[Waypoint], float]:
    """Check every row and turn the NAV_WAYPOINTs into planner way-points (and the last one's
    param4). Raises RouteError at the first row that is not sane."""
    for k, it in enumerate(items):
        if it.seq != k:
            raise RouteError(k, mav.MAV_MISSION_INVALID_SEQUENCE, f"seq {it.seq} at row {k}")
    if len(items) <= 1:
        return [], math.nan
    home = items[0]
    if not (_finite(home.x) and _finite(home.y)):
        raise RouteError(0, mav.MAV_MISSION_INVALID_PARAM5_X,
                         f"home ({home.x:g}, {home.y:g}) is not a finite position")
    if origin_latlon is None and home.is_global:
        if abs(home.x) > 1e-9 or abs(home.y) > 1e-9:
            if not valid_origin(home.x, home.y):  # it would be the origin of every way-point
                raise RouteError(0, mav.MAV_MISSION_INVALID_PARAM5_X,
                                 f"home ({home.x:g}, {home.y:g}) is not a usable latitude, "
                                 "longitude (|lat| <= 89.9, |lon| <= 180)")
            origin_latlon = (home.x, home.y)

    sgn, u2 = 1, settings.u2_mps
    wps: list[Waypoint] = []
    final_yaw = math.nan
    for it in items[1:]:
        cmd = it.command
        if cmd == CMD_WAYPOINT:
            wps.append(_waypoint(it, sgn, u2, settings, origin_latlon))
            final_yaw = it.param4
        elif cmd == CMD_REVERSE:
            if it.param1 not in (0.0, 1.0):
                raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM1, "reverse must be 0 or 1")
            sgn = -1 if it.param1 == 1.0 else 1
        elif cmd == CMD_SPEED:
            if it.param2 == -1.0:  # -1: no change, per MAV_CMD_DO_CHANGE_SPEED
                continue
            if not (_finite(it.param2) and 0.0 < it.param2 <= 50.0):
                raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM2, "speed must be in (0, 50] m/s")
            u2 = float(it.param2)
        else:
            supported = ", ".join(command_name(c) for c in SUPPORTED_COMMANDS)
            raise RouteError(it.seq, mav.MAV_MISSION_UNSUPPORTED,
                             f"{command_name(cmd)} not supported; supported: {supported}")
    if not wps:
        raise RouteError(len(items) - 1, mav.MAV_MISSION_INVALID, "no NAV_WAYPOINT in the mission")
    return wps, final_yaw


def check_mission(
    items: Sequence[MissionItem],
    settings: RouteSettings | None = None,
    origin_latlon: tuple[float, float] | None = None,
) -> None:
    """Raise RouteError (item named, MAV_MISSION_RESULT set) unless every row is one the
    service would take: finite coordinates, supported commands and frames, way-points within
    `settings.max_dist_m` of home. The planner's own checks (which need the start) come later."""
    _walk(tuple(items), settings or RouteSettings(), origin_latlon)


def build_route(
    items: Sequence[MissionItem],
    settings: RouteSettings,
    origin_latlon: tuple[float, float] | None = None,
    start_xy: tuple[float, float] | None = None,
) -> Route:
    """Validate (check_mission) and plan a mission. Raises RouteError naming the item and the
    reason.

    origin_latlon is the latitude/longitude of the local NED origin, for global frames; when
    the firmware gave none, a global home row (row 0) stands in for it.
    """
    items = tuple(items)
    wps, final_yaw = _walk(items, settings, origin_latlon)
    if not wps:
        return Route(items, None, False)

    given = _finite(final_yaw)
    if given:
        theta_n = math.radians(final_yaw)
    else:  # the direction the vehicle travels on the last segment
        a = wps[-2] if len(wps) > 1 else None
        ax, ay = (a.x_m, a.y_m) if a is not None else (start_xy or (wps[-1].x_m, wps[-1].y_m))
        s = wps[-1].sgn
        dx, dy = wps[-1].x_m - ax, wps[-1].y_m - ay
        theta_n = math.atan2(s * dy, s * dx) if (dx or dy) else 0.0
    try:
        p = plan(wps, theta_n, settings.kp, settings.eta, start_xy=start_xy)
    except VfoInputError as exc:
        seq = wps[exc.item - 1].seq if exc.item else None
        raise RouteError(seq, mav.MAV_MISSION_INVALID, exc.rule) from exc
    return Route(items, p, given)


def _waypoint(
    it: MissionItem,
    sgn: int,
    u2: float,
    settings: RouteSettings,
    origin: tuple[float, float] | None,
) -> Waypoint:
    if it.frame in LOCAL_FRAMES:
        x, y = it.x, it.y
    elif it.frame in GLOBAL_FRAMES:
        if origin is None:
            raise RouteError(it.seq, mav.MAV_MISSION_ERROR, "global frame but no origin/home known")
        if not _finite(it.x):
            raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM5_X,
                             f"latitude {it.x:g} is not a finite number")
        if not _finite(it.y):
            raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM6_Y,
                             f"longitude {it.y:g} is not a finite number")
        if not -90.0 <= it.x <= 90.0:
            raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM5_X,
                             f"latitude {it.x:g} out of range [-90, 90]")
        if not -180.0 <= it.y <= 180.0:
            raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM6_Y,
                             f"longitude {it.y:g} out of range [-180, 180]")
        x, y = latlon_to_ned(it.x, it.y, origin[0], origin[1])
    else:
        raise RouteError(it.seq, mav.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {it.frame} not supported")
    if not _finite(x):
        raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM5_X, f"x {x:g} is not a finite number")
    if not _finite(y):
        raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM6_Y, f"y {y:g} is not a finite number")
    dist_m = math.hypot(x, y)  # from home: the local NED origin
    if not dist_m <= settings.max_dist_m:
        dist, limit = _distance_text(dist_m), _distance_text(settings.max_dist_m)
        if dist == limit:  # "5.0 km from home, over the 5.0 km limit" would read as a bug
            dist = f"just over {limit}"
        raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM5_X,
                         f"way-point {dist} from home, over the {limit} limit (VFO_MAX_DIST)")
    r = it.param2
    if not (_finite(r) and r >= 0.0):
        raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM2, "acceptance radius must be >= 0")
    if not (_finite(it.param4) or math.isnan(it.param4)):
        raise RouteError(it.seq, mav.MAV_MISSION_INVALID_PARAM4, "yaw must be finite or NaN")
    return Waypoint(x, y, sgn, r if r > 0.0 else settings.eps_m, u2, it.seq)
