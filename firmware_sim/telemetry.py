"""Builders for the messages the simulated rover sends (pymavlink objects, not yet packed).

Every time field carries simulated time. The pose messages are built from one odometry
`Sample` and carry its time stamp, so ODOMETRY, LOCAL_POSITION_NED and ATTITUDE of one sample
agree to the microsecond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from firmware_sim.sensor import Sample
from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.core.unicycle import wrap_pi

NAN = float("nan")
# MAVLink: an unknown covariance has NaN as its first element.
_UNKNOWN_COVARIANCE = [NAN] + [0.0] * 20
_STATUSTEXT_LEN = 50

# Rover custom modes (ArduPilot numbering) that this sim implements.
MODE_MANUAL, MODE_HOLD, MODE_GUIDED = 0, 4, 15
MODE_NAMES = {MODE_MANUAL: "MANUAL", MODE_HOLD: "HOLD", MODE_GUIDED: "GUIDED"}

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)


@dataclass(frozen=True, slots=True)
class Home:
    lat_deg: float = -35.363261  # ArduPilot SITL's default location
    lon_deg: float = 149.165230
    alt_m: float = 584.0


def heartbeat(custom_mode: int, armed: bool):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    status = mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom_mode, status, 3
    )


def _quat_from_yaw(yaw: float) -> list[float]:
    return [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]


def odometry(s: Sample):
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


def local_position_ned(s: Sample):
    vn, ve = s.speed * math.cos(s.theta), s.speed * math.sin(s.theta)
    return mav.MAVLink_local_position_ned_message(s.t_ms, s.x, s.y, 0.0, vn, ve, 0.0)


def attitude(s: Sample):
    return mav.MAVLink_attitude_message(s.t_ms, 0.0, 0.0, wrap_pi(s.theta), 0.0, 0.0, s.yaw_rate)


def heading_cdeg(theta: float) -> int:
    return round(math.degrees(theta) % 360.0 * 100.0) % 36000


def global_position_int(s: Sample, home: Home):
    lat, lon = ned_to_latlon(s.x, s.y, home.lat_deg, home.lon_deg)
    vn, ve = s.speed * math.cos(s.theta), s.speed * math.sin(s.theta)
    return mav.MAVLink_global_position_int_message(
        s.t_ms,
        round(lat * 1e7),
        round(lon * 1e7),
        round(home.alt_m * 1000.0),
        0,
        round(vn * 100.0),
        round(ve * 100.0),
        0,
        heading_cdeg(s.theta),
    )


def sys_status():
    return mav.MAVLink_sys_status_message(
        _SENSORS, _SENSORS, _SENSORS, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0
    )


def gps_global_origin(home: Home, now_ms: int):
    return mav.MAVLink_gps_global_origin_message(
        round(home.lat_deg * 1e7),
        round(home.lon_deg * 1e7),
        round(home.alt_m * 1000.0),
        now_ms * 1000,
    )


def home_position(home: Home, now_ms: int):
    return mav.MAVLink_home_position_message(
        round(home.lat_deg * 1e7),
        round(home.lon_deg * 1e7),
        round(home.alt_m * 1000.0),
        0.0,  # home is the local origin
        0.0,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        now_ms * 1000,
    )


def autopilot_version(sysid: int):
    zeros8 = [0] * 8
    return mav.MAVLink_autopilot_version_message(
        CAPABILITIES,
        0x00010000 | mav.FIRMWARE_VERSION_TYPE_DEV,
        0,
        0,
        0,
        zeros8,
        zeros8,
        zeros8,
        0,
        0,
        sysid,
    )


def statustext(severity: int, text: str):
    data = text.encode("ascii", "replace")[:_STATUSTEXT_LEN]
    return mav.MAVLink_statustext_message(severity, data)


def command_ack(command: int, result: int, to_sys: int, to_comp: int):
    return mav.MAVLink_command_ack_message(command, result, 0, 0, to_sys, to_comp)
