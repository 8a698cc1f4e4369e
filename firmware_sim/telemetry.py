"""Builders for the messages the simulated rover sends (pymavlink objects, not yet packed).

Every time field carries simulated time. The pose messages are built from one odometry
`Sample` and carry its time stamp, so ODOMETRY, LOCAL_POSITION_NED and ATTITUDE of one sample
agree to the microsecond. Messages the service also sends come from its builders
(vfo_rt.mavlink.telemetry), given the simulated rover's own values; ODOMETRY is the sim's own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.sensor import Sample
from vfo_rt.core.unicycle import wrap_pi
from vfo_rt.mavlink import modes
from vfo_rt.mavlink import telemetry as shared

NAN = float("nan")
# MAVLink: an unknown covariance has NaN as its first element.
_UNKNOWN_COVARIANCE = [NAN] + [0.0] * 20
_STATUSTEXT_LEN = 50

# Rover custom modes (ArduPilot numbering) that this sim implements.
MODE_MANUAL, MODE_HOLD, MODE_GUIDED = modes.MANUAL, modes.HOLD, modes.GUIDED
MODE_NAMES = {m: modes.name(m) for m in (MODE_MANUAL, MODE_HOLD, MODE_GUIDED)}

_SENSORS: int = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
CAPABILITIES: int = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)


@dataclass(frozen=True, slots=True)
class Home:
    lat_deg: float = -35.363261  # ArduPilot SITL's default location
    lon_deg: float = 149.165230
    alt_m: float = 584.0


def heartbeat(custom_mode: int, armed: bool) -> Any:
    return shared.heartbeat(custom_mode, armed)


def _quat_from_yaw(yaw: float) -> list[float]:
    return [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]


def odometry(s: Sample) -> Any:
    return mav.MAVLink_odometry_message(
        s.t_ms * 1000,
        mav.MAV_FRAME_LOCAL_NED,
        mav.MAV_FRAME_BODY_FRD,
        s.x,
        s.y,
        0.0,
        _quat_from_yaw(wrap_pi(s.theta)),
        s.speed,  # body frame: all forward, a unicycle does not slip sideways
        0.0,
        0.0,
        0.0,
        0.0,
        s.yaw_rate,
        _UNKNOWN_COVARIANCE,
        _UNKNOWN_COVARIANCE,
        0,
        mav.MAV_ESTIMATOR_TYPE_AUTOPILOT,
        100,
    )


def local_position_ned(s: Sample) -> Any:
    return shared.local_position(s.t_ms, s.x, s.y, s.theta, s.speed)


def attitude(s: Sample) -> Any:
    return shared.attitude(s.t_ms, wrap_pi(s.theta), s.yaw_rate)


def global_position_int(s: Sample, home: Home) -> Any:
    return shared.global_position(s.t_ms, s.x, s.y, s.theta, s.speed,
                                  (home.lat_deg, home.lon_deg), home.alt_m)


def sys_status() -> Any:
    return shared.sys_status(True, 0.0, 0, sensors=_SENSORS, voltage_mv=12600)


def gps_global_origin(home: Home, now_ms: int) -> Any:
    return shared.gps_origin(now_ms, (home.lat_deg, home.lon_deg), home.alt_m)


def home_position(home: Home, now_ms: int) -> Any:
    return shared.home_position(now_ms, (home.lat_deg, home.lon_deg), home.alt_m)


def autopilot_version(sysid: int) -> Any:
    return shared.autopilot_version(
        CAPABILITIES, shared.FIRMWARE_VERSION | mav.FIRMWARE_VERSION_TYPE_DEV, sysid)


def statustext(severity: int, text: str) -> Any:
    data = text.encode("ascii", "replace")[:_STATUSTEXT_LEN]
    return mav.MAVLink_statustext_message(severity, data)


def command_ack(command: int, result: int, to_sys: int, to_comp: int) -> Any:
    return shared.command_ack(command, result, to_sys, to_comp)
