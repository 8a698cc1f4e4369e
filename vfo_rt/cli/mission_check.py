"""The upload tool's check before it sends a mission: the service's own `check_mission`, with
the vehicle's VFO_MAX_DIST and local origin when it tells them, so a mission the service would
refuse is refused here with the same words and nothing goes on the link.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import RouteError, RouteSettings, check_mission

ASK_WAIT_S = 1.0  # how long to wait for the vehicle's limit and origin
_MAX_DIST = "VFO_MAX_DIST"


def ask_vehicle(
    conn: Any, target_system: int, target_component: int, wait_s: float = ASK_WAIT_S
) -> tuple[float | None, tuple[float, float] | None]:
    """(VFO_MAX_DIST, (origin latitude, longitude)) as the vehicle reports them; None for what
    it did not say within `wait_s` (a vehicle that is not vfo-rt, or no origin yet)."""
    conn.mav.send(mav.MAVLink_param_request_read_message(
        target_system, target_component, _MAX_DIST.encode(), -1))
    conn.mav.send(mav.MAVLink_command_long_message(
        target_system, target_component, mav.MAV_CMD_REQUEST_MESSAGE, 0,
        mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0))
    max_dist: float | None = None
    origin: tuple[float, float] | None = None
    deadline = time.monotonic() + wait_s
    while (max_dist is None or origin is None) and (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type=["PARAM_VALUE", "GPS_GLOBAL_ORIGIN"], blocking=True,
                              timeout=left)
        if msg is None:
            break
        if msg.get_srcSystem() != target_system:
            continue
        if msg.get_type() == "PARAM_VALUE":
            if str(msg.param_id).rstrip("\x00") == _MAX_DIST:
                max_dist = float(msg.param_value)
        else:
            origin = (msg.latitude / 1e7, msg.longitude / 1e7)
    return max_dist, origin


def read_param(
    conn: Any, target_system: int, target_component: int, name: str, wait_s: float = ASK_WAIT_S
) -> float | None:
    """One parameter of the vehicle, or None if it does not answer within `wait_s`."""
    conn.mav.send(mav.MAVLink_param_request_read_message(
        target_system, target_component, name.encode(), -1))
    deadline = time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=left)
        if msg is None:
            return None
        if msg.get_srcSystem() == target_system and str(msg.param_id).rstrip("\x00") == name:
            return float(msg.param_value)
    return None


def refusal(
    items: Sequence[MissionItem],
    max_dist_m: float | None,
    origin_latlon: tuple[float, float] | None,
) -> RouteError | None:
    """What the service would refuse this mission with, or None."""
    settings = RouteSettings() if max_dist_m is None else RouteSettings(max_dist_m=max_dist_m)
    try:
        check_mission(items, settings, origin_latlon)
    except RouteError as exc:
        return exc
    return None
