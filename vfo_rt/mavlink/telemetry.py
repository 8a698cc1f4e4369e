"""The messages the service streams to ground stations, built from plain values (no I/O).

The vehicle identity is an ArduPilot ground rover, so QGroundControl, MAVProxy and MAVSDK
all read modes, arming and parameters the way they do for ArduPilot Rover. Time fields
carry the firmware's time (time_boot_ms of the latest odometry sample).

The simulated rover (firmware_sim) builds the same messages with these builders, passing its
own sensors, altitude and identity where the defaults are the service's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.mavlink import modes

# What SYS_STATUS reports: the pose source as "GPS" and the heading as "gyro", so ground
# stations show odometry health. The fence bit is reported healthy (no fence), as ArduPilot
# does: MAVProxy announces "fence breach" when that bit is absent from the health mask.
SENSORS: int = mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_GPS
FENCE: int = mav.MAV_SYS_STATUS_GEOFENCE
CAPABILITIES: int = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                     | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                     | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                     | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
FIRMWARE_VERSION = 0x00010000  # 0.1.0 in AUTOPILOT_VERSION's major.minor.patch.type layout


def heartbeat(mode: int, armed: bool, critical: bool = False) -> Any:
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    if mode == modes.AUTO:
        base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if critical:
        state = mav.MAV_STATE_CRITICAL
    else:
        state = mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, state, 3)


def sys_status(odometry_ok: bool, load_share: float, bad_frames: int, sensors: int = SENSORS,
               voltage_mv: int = 0, battery: tuple[int, int, int] | None = None,
               fence: tuple[bool, bool] | None = None) -> Any:
    """`sensors` present and enabled, healthy while the odometry is (the fence always).
    `battery`: the autopilot's (voltage mV, current cA, remaining %), else unknown.
    `fence`: (enabled, breached) of a stored fence: the geofence bit is present, enabled
    as it is, healthy unless breached."""
    health = (sensors if odometry_ok else 0) | FENCE
    present = enabled = sensors
    if fence is not None:
        present |= FENCE
        if fence[0]:
            enabled |= FENCE
        if fence[1]:
            health &= ~FENCE
    load = int(min(1000, max(0.0, load_share) * 1000))
    volt, amps, left = battery if battery is not None else (voltage_mv, -1, -1)
    return mav.MAVLink_sys_status_message(present, enabled, health, load, volt, amps, left, 0,
                                          bad_frames & 0xFFFF, 0, 0, 0, 0)


def local_position(t_ms: int, x_m: float, y_m: float, yaw_rad: float, u2_mps: float) -> Any:
    return mav.MAVLink_local_position_ned_message(
        t_ms, x_m, y_m, 0.0, u2_mps * math.cos(yaw_rad), u2_mps * math.sin(yaw_rad), 0.0)


def attitude(t_ms: int, yaw_rad: float, u1_radps: float) -> Any:
    return mav.MAVLink_attitude_message(t_ms, 0.0, 0.0, yaw_rad, 0.0, 0.0, u1_radps)


def global_position(t_ms: int, x_m: float, y_m: float, yaw_rad: float, u2_mps: float,
                    origin: tuple[float, float], alt_m: float = 0.0) -> Any:
    """`origin` (lat, lon in deg) is the local NED origin at `alt_m` (AMSL); the rover stays
    on the ground there (relative altitude 0)."""
    lat, lon = ned_to_latlon(x_m, y_m, *origin)
    hdg = round(math.degrees(yaw_rad) * 100) % 36000
    return mav.MAVLink_global_position_int_message(
        t_ms, round(lat * 1e7), round(lon * 1e7), round(alt_m * 1000.0), 0,
        round(u2_mps * math.cos(yaw_rad) * 100), round(u2_mps * math.sin(yaw_rad) * 100), 0, hdg)


def home_position(t_ms: int, origin: tuple[float, float], alt_m: float = 0.0) -> Any:
    """Home is the local origin (its local x, y, z are 0)."""
    return mav.MAVLink_home_position_message(
        round(origin[0] * 1e7), round(origin[1] * 1e7), round(alt_m * 1000.0), 0.0, 0.0, 0.0,
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_ms * 1000)


def gps_origin(t_ms: int, origin: tuple[float, float], alt_m: float = 0.0) -> Any:
    return mav.MAVLink_gps_global_origin_message(
        round(origin[0] * 1e7), round(origin[1] * 1e7), round(alt_m * 1000.0), t_ms * 1000)


def nav_controller_output(theta_a_rad: float, target_bearing_rad: float, wp_dist_m: float,
                          xtrack_m: float) -> Any:
    """nav_bearing = theta_a (the VFO's auxiliary orientation), target_bearing = bearing to
    the active way-point, wp_dist = ||e_i||, xtrack = distance from the segment line."""
    return mav.MAVLink_nav_controller_output_message(
        0.0, 0.0, int(round(math.degrees(math.remainder(theta_a_rad, 2 * math.pi)))),
        int(round(math.degrees(target_bearing_rad))), min(int(round(wp_dist_m)), 65535),
        0.0, 0.0, float(xtrack_m))


def autopilot_version(capabilities: int = CAPABILITIES, version: int = FIRMWARE_VERSION,
                      uid: int = 0) -> Any:
    return mav.MAVLink_autopilot_version_message(
        capabilities, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)


def command_ack(command: int, result: int, to_sys: int, to_comp: int) -> Any:
    return mav.MAVLink_command_ack_message(command, result, 0, 0, to_sys, to_comp)


def named_values(t_ms: int, names: Sequence[str], values: Sequence[float]) -> list[Any]:
    return [mav.MAVLink_named_value_float_message(t_ms, n.encode(), v)
            for n, v in zip(names, values, strict=True)]
