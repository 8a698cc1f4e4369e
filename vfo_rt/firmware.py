"""The firmware side of the service, sans-IO: odometry in, setpoints and upkeep out.

Reads ODOMETRY (local NED) or LOCAL_POSITION_NED + ATTITUDE, whichever the firmware sends;
tracks the firmware's mode and armed state from its HEARTBEAT; asks for the streams it needs;
and drives the firmware toward the state the service wants (GUIDED + armed while driving)
with bounded retries. Paper (x, y, theta) = NED (north, east, yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

ROVER_HOLD, ROVER_GUIDED = 4, 15
SETPOINT_TYPE_MASK = 0x05E7  # ArduPilot Rover "velocity + yaw rate": vx, vy, yaw_rate used
COMMAND_RETRY_S = 0.5


@dataclass(slots=True)
class Odometry:
    t_s: float  # firmware time of the sample
    theta_rad: float
    x_m: float
    y_m: float
    wall_s: float  # when it arrived (service wall clock)
    time_boot_ms: int  # as stamped by the firmware; the answering setpoint carries it back


def yaw_from_quaternion(q: Any) -> float:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class FirmwareSide:
    def __init__(self, sysid: int, fw_sysid: int = 1, fw_compid: int = 1) -> None:
        self.sysid = sysid
        self.fw_sysid = fw_sysid
        self.fw_compid = fw_compid
        self.odom: Odometry | None = None
        self.odom_seq = 0  # counts new samples
        self.uses_odometry_msg = False
        self._lpn: Any = None
        self._att: Any = None
        self.fw_mode: int | None = None
        self.fw_armed = False
        self.last_heartbeat_wall: float | None = None
        self.origin_latlon: tuple[float, float] | None = None
        self.global_pos: Any = None
        self.want_armed = False
        self._next_cmd_wall = 0.0
        self.statustexts: list[str] = []  # firmware STATUSTEXTs to relay to ground stations

    # ---- input -------------------------------------------------------------------------
    def handle(self, msg: Any, wall_s: float) -> bool:
        """Take one message from the firmware link. True when it produced a new odometry sample."""
        if msg.get_srcSystem() != self.fw_sysid:
            return False
        t = msg.get_type()
        if t == "ODOMETRY":
            if msg.frame_id not in (mav.MAV_FRAME_LOCAL_NED,):
                return False  # other frames don't share the NED axes; LPN + ATTITUDE instead
            self.uses_odometry_msg = True
            return self._sample(msg.time_usec // 1000, msg.time_usec * 1e-6,
                                yaw_from_quaternion(msg.q), msg.x, msg.y, wall_s)
        if t == "LOCAL_POSITION_NED":
            self._lpn = msg
            return self._pair(wall_s)
        if t == "ATTITUDE":
            self._att = msg
            return self._pair(wall_s)
        if t == "HEARTBEAT":
            if msg.get_srcComponent() == self.fw_compid and msg.type != mav.MAV_TYPE_GCS:
                self.fw_mode = int(msg.custom_mode)
                self.fw_armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self.last_heartbeat_wall = wall_s
        elif t == "GPS_GLOBAL_ORIGIN":
            self.origin_latlon = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif t == "HOME_POSITION" and self.origin_latlon is None:
            self.origin_latlon = (msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif t == "GLOBAL_POSITION_INT":
            self.global_pos = msg
        elif t == "STATUSTEXT" and len(self.statustexts) < 16:
            self.statustexts.append(str(msg.text))
        return False

    def _pair(self, wall_s: float) -> bool:
        if self.uses_odometry_msg or self._lpn is None or self._att is None:
            return False
        lpn, att = self._lpn, self._att
        if lpn.time_boot_ms != att.time_boot_ms:
            return False  # wait for the matching half of the sample
        self._lpn = self._att = None
        return self._sample(lpn.time_boot_ms, lpn.time_boot_ms * 1e-3, att.yaw, lpn.x, lpn.y, wall_s)

    def _sample(self, t_ms: int, t_s: float, yaw: float, x: float, y: float, wall_s: float) -> bool:
        if not (math.isfinite(yaw) and math.isfinite(x) and math.isfinite(y)):
            return False
        if self.odom is not None and t_ms < self.odom.time_boot_ms:
            # Time went backwards: the firmware restarted. Take the new time base.
            pass
        self.odom = Odometry(t_s, yaw, x, y, wall_s, int(t_ms))
        self.odom_seq += 1
        return True

    # ---- output ------------------------------------------------------------------------
    def setpoint(self, u1_radps: float, u2_mps: float, time_boot_ms: int) -> Any:
        return mav.MAVLink_set_position_target_local_ned_message(
            time_boot_ms & 0xFFFFFFFF, self.fw_sysid, self.fw_compid, mav.MAV_FRAME_BODY_NED,
            SETPOINT_TYPE_MASK, 0.0, 0.0, 0.0, u2_mps, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, u1_radps,
        )

    def stream_requests(self, rate_hz: float) -> list[Any]:
        """Ask for odometry at the loop rate (both forms: the firmware sends what it has)."""
        us = 1e6 / rate_hz
        out = []
        for msg_id, interval in (
            (mav.MAVLINK_MSG_ID_ODOMETRY, us),
            (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, us),
            (mav.MAVLINK_MSG_ID_ATTITUDE, us),
            (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2e5),
        ):
            out.append(self._command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval))
        out.append(self._command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
        return out

    def companion_heartbeat(self) -> Any:
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
        )

    def upkeep(self, wall_s: float) -> list[Any]:
        """Commands that move the firmware toward the wanted state, at most every 0.5 s."""
        if wall_s < self._next_cmd_wall or self.fw_mode is None:
            return []
        out = []
        if self.want_armed:
            if self.fw_mode != ROVER_GUIDED:
                out.append(self.set_mode_cmd(ROVER_GUIDED))
            if not self.fw_armed:
                out.append(self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        elif self.fw_armed:
            out.append(self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0))
        if out:
            self._next_cmd_wall = wall_s + COMMAND_RETRY_S
        return out

    def engage(self, armed: bool, wall_s: float) -> list[Any]:
        """The operator armed or disarmed: act at once, then keep at it in upkeep()."""
        self.want_armed = armed
        self._next_cmd_wall = 0.0
        if self.fw_mode is None:  # no heartbeat yet: send anyway, the firmware may still listen
            self.fw_mode = -1
        out = self.upkeep(wall_s)
        if not armed:
            out.insert(0, self.set_mode_cmd(ROVER_HOLD))
        return out

    def handle_ack(self, msg: Any) -> None:
        """Believe an accepted arm/mode command before the next heartbeat confirms it."""
        if msg.result != mav.MAV_RESULT_ACCEPTED:
            return
        if msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            self.fw_armed = self.want_armed
        elif msg.command == mav.MAV_CMD_DO_SET_MODE:
            self.fw_mode = ROVER_GUIDED if self.want_armed else ROVER_HOLD

    def set_mode_cmd(self, mode: int) -> Any:
        return self._command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def _command(self, cmd: int, p1: float = 0, p2: float = 0, p3: float = 0) -> Any:
        return mav.MAVLink_command_long_message(
            self.fw_sysid, self.fw_compid, cmd, 0, p1, p2, p3, 0, 0, 0, 0
        )

    @property
    def ready(self) -> bool:
        return self.fw_armed and self.fw_mode == ROVER_GUIDED
