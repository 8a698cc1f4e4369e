"""The simulated rover's MAVLink behaviour, sans IO: ArduPilot Rover in GUIDED, on a subset.

`Vehicle` owns the sim clock (whole milliseconds), the plant and the odometry sensor. Feed it
decoded messages with `handle(msg)` and advance it with `step(dt_ms)`; both return the messages
to send. No sockets, no wall clock: the runner decides when to step.

Velocity setpoints are SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED, BODY_OFFSET_NED or
LOCAL_OFFSET_NED with "velocity + yaw rate" used; vx is the signed forward speed in all three
(as Rover treats a speed + turn-rate target), vy is ignored since a unicycle cannot move
sideways, yaw_rate is the turn rate. They are obeyed only when armed and in GUIDED.

For lockstep, `awaiting_ms` is the time stamp (ms) of the ODOMETRY sample sent at the last
tick, until a setpoint with that time_boot_ms arrives; None when nothing is awaited.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mav

from firmware_sim import telemetry as tm
from firmware_sim.streams import DATA_STREAMS, ODOMETRY, Streams
from vfo_rt.core.plant import Plant
from vfo_rt.core.sensor import OdometrySensor, Sample
from vfo_rt.mavlink.mission_server import MissionServer

MODES = frozenset(tm.MODE_NAMES)
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: skip checks
SETPOINT_FRAMES = frozenset(
    {mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED}
)
# type_mask bits for "velocity + yaw rate": these must be set (ignored fields) ...
_MASK_IGNORED = (
    mav.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)
# ... and these clear (used fields; FORCE_SET means accelerations are forces).
_MASK_USED = (
    mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_FORCE_SET
)
STATUSTEXT_EVERY_MS = 5000  # rate limit per kind of complaint
_TELEMETRY_IDS = frozenset(
    {
        ODOMETRY,
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mav.MAVLINK_MSG_ID_ATTITUDE,
        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    }
)


def velocity_yaw_rate_mask(type_mask: int) -> bool:
    return (type_mask & _MASK_IGNORED) == _MASK_IGNORED and not type_mask & _MASK_USED


@dataclass
class VehicleConfig:
    sysid: int = 1
    compid: int = 1
    mode: int = tm.MODE_HOLD
    guided_timeout_s: float = 3.0  # like ArduPilot GUID_TIMEOUT
    odometry_period_ms: int = 20
    home: tm.Home = field(default_factory=tm.Home)


class Vehicle:
    def __init__(self, cfg: VehicleConfig, plant: Plant, sensor: OdometrySensor | None = None):
        if cfg.mode not in MODES:
            raise ValueError(f"unsupported start mode {cfg.mode}")
        self.cfg = cfg
        self.plant = plant
        self.sensor = sensor or OdometrySensor()
        self.streams = Streams(cfg.odometry_period_ms)
        self.now_ms = 0
        self.mode = cfg.mode
        self.armed = False
        self.setpoint: tuple[float, float] | None = None  # (yaw rate, speed) while obeyed
        self.setpoint_ms = 0
        self.last_setpoint: tuple[float, float] | None = None  # last received, for status
        self.estimate: Sample | None = None
        self.awaiting_ms: int | None = None
        self.ignored_setpoints = 0
        self._last_text_ms: dict[str, int] = {}
        self._timeout_ms = round(cfg.guided_timeout_s * 1000.0)
        # Like an autopilot, it stores whatever mission a ground station uploads (it never flies
        # one: the controller service does), so mission tools work against it too.
        self.missions = MissionServer(cfg.sysid, cfg.compid, lambda items: None,
                                      lambda items, plan: None)

    # -- clock ------------------------------------------------------------------------------

    @property
    def odometry_period_ms(self) -> int:
        return self.streams.period_ms[ODOMETRY]

    def start(self) -> list:
        """Messages due at t = 0 (the first odometry sample among them)."""
        return self._tick()

    def step(self, dt_ms: int) -> list:
        """Integrate dt_ms with the current command, then publish what is due at the new time."""
        out: list = []
        if self.setpoint is not None and self.now_ms - self.setpoint_ms > self._timeout_ms:
            self.setpoint = None
            out.append(
                tm.statustext(mav.MAV_SEVERITY_WARNING, "Guided: setpoint timeout, stopping")
            )
        u1, u2 = self.command
        self.plant.step(u1, u2, dt_ms / 1000.0)
        self.now_ms += dt_ms
        out.extend(o.msg for o in self.missions.poll(self.now_ms / 1000.0))
        out.extend(self._tick())
        return out

    @property
    def command(self) -> tuple[float, float]:
        """(yaw rate, forward speed) the motors are asked for now."""
        if self.armed and self.mode == tm.MODE_GUIDED and self.setpoint is not None:
            return self.setpoint
        return 0.0, 0.0

    # -- telemetry --------------------------------------------------------------------------

    def _tick(self) -> list:
        out = []
        self.awaiting_ms = None
        for msg_id in self.streams.due(self.now_ms):
            if msg_id == ODOMETRY:
                p = self.plant
                s = self.sensor.sample(self.now_ms, p.theta, p.x, p.y, p.u2, p.u1)
                if s is None:
                    continue
                self.estimate = s
                if self.streams.enabled[ODOMETRY]:
                    out.append(tm.odometry(s))
                    self.awaiting_ms = s.t_ms
            elif self.streams.enabled[msg_id]:
                msg = self._build(msg_id)
                if msg is not None:
                    out.append(msg)
        return out

    def _build(self, msg_id: int):
        """One message by id, or None if there is nothing to report yet (no estimate)."""
        s = self.estimate
        match msg_id:
            case mav.MAVLINK_MSG_ID_HEARTBEAT:
                return tm.heartbeat(self.mode, self.armed)
            case mav.MAVLINK_MSG_ID_SYS_STATUS:
                return tm.sys_status()
            case mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                return tm.gps_global_origin(self.cfg.home, self.now_ms)
            case mav.MAVLINK_MSG_ID_HOME_POSITION:
                return tm.home_position(self.cfg.home, self.now_ms)
            case mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                return tm.autopilot_version(self.cfg.sysid)
        if s is None:
            return None
        match msg_id:
            case mav.MAVLINK_MSG_ID_ODOMETRY:
                return tm.odometry(s)
            case mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                return tm.local_position_ned(s)
            case mav.MAVLINK_MSG_ID_ATTITUDE:
                return tm.attitude(s)
            case mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                return tm.global_position_int(s, self.cfg.home)
        return None

    def pending_odometry(self):
        """The ODOMETRY message lockstep is waiting on (re-sent to a client that just joined)."""
        if self.awaiting_ms is None or self.estimate is None:
            return None
        return tm.odometry(self.estimate)

    def _text_limited(self, key: str, severity: int, text: str) -> list:
        last = self._last_text_ms.get(key)
        if last is not None and self.now_ms - last < STATUSTEXT_EVERY_MS:
            return []
        self._last_text_ms[key] = self.now_ms
        return [tm.statustext(severity, text)]

    # -- input ------------------------------------------------------------------------------

    def _for_me(self, msg, has_component: bool = True) -> bool:
        if msg.target_system not in (0, self.cfg.sysid):
            return False
        return not has_component or msg.target_component in (0, self.cfg.compid)

    def handle(self, msg) -> list:
        """React to one decoded message at the current sim time."""
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":  # the one of every step, looked at first
            return self._setpoint(msg) if self._for_me(msg) else []
        if kind.startswith("MISSION_"):
            return [o.msg for o in self.missions.handle(msg, self.now_ms / 1000.0)]
        match kind:
            case "COMMAND_LONG" if self._for_me(msg):
                p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6)
                return self._command(msg, msg.command, p)
            case "COMMAND_INT" if self._for_me(msg):
                p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y)
                return self._command(msg, msg.command, p)
            case "SET_MODE" if self._for_me(msg, has_component=False):
                res = self._set_mode(msg.base_mode, msg.custom_mode)
                # ArduPilot acks SET_MODE with COMMAND_ACK carrying the message id.
                return [self._ack(msg, mav.MAVLINK_MSG_ID_SET_MODE, res)]
            case "REQUEST_DATA_STREAM" if self._for_me(msg):
                rate = msg.req_message_rate if msg.start_stop else 0
                for msg_id in DATA_STREAMS.get(msg.req_stream_id, ()):
                    self.streams.set_rate_hz(msg_id, rate, self.now_ms)
        return []

    def _ack(self, msg, command: int, result: int):
        return tm.command_ack(command, result, msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, msg, command: int, p: tuple) -> list:
        extra: list = []
        match command:
            case mav.MAV_CMD_COMPONENT_ARM_DISARM:
                res = self._arm_disarm(p[0], p[1])
            case mav.MAV_CMD_DO_SET_MODE:
                res = self._set_mode(p[0], p[1])
            case mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                ok = _is_int(p[0]) and math.isfinite(p[1])
                ok = ok and self.streams.set_interval_us(int(p[0]), p[1], self.now_ms)
                res = mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED
            case mav.MAV_CMD_REQUEST_MESSAGE:
                res, extra = self._request_message(p[0])
            case mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                res, extra = mav.MAV_RESULT_ACCEPTED, [tm.autopilot_version(self.cfg.sysid)]
            case _:
                res = mav.MAV_RESULT_UNSUPPORTED
        return [self._ack(msg, command, res), *extra]

    def _arm_disarm(self, p1: float, p2: float) -> int:
        if p1 == 0:
            self.armed = False
            self.setpoint = None
            return mav.MAV_RESULT_ACCEPTED
        if p1 != 1:
            return mav.MAV_RESULT_DENIED
        # The one pre-arm check: a position estimate must exist (it may not, with odometry delay).
        if self.estimate is None and p2 != FORCE_MAGIC:
            return mav.MAV_RESULT_FAILED
        self.armed = True
        return mav.MAV_RESULT_ACCEPTED

    def _set_mode(self, base_mode: float, custom_mode: float) -> int:
        if not (_is_int(base_mode) and _is_int(custom_mode)):
            return mav.MAV_RESULT_DENIED
        if not int(base_mode) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        mode = int(custom_mode)
        if mode not in MODES:  # AUTO (10) and the rest are not simulated
            return mav.MAV_RESULT_DENIED
        if mode != self.mode:
            self.mode = mode
            self.setpoint = None  # a new GUIDED starts stopped, as Rover does
        return mav.MAV_RESULT_ACCEPTED

    def _request_message(self, p1: float) -> tuple[int, list]:
        if not _is_int(p1):
            return mav.MAV_RESULT_DENIED, []
        msg_id = int(p1)
        if msg_id not in self.streams and msg_id != mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mav.MAV_RESULT_DENIED, []
        msg = self._build(msg_id)
        if msg is None:  # a pose message before the first estimate
            return mav.MAV_RESULT_FAILED, []
        return mav.MAV_RESULT_ACCEPTED, [msg]

    def _setpoint(self, msg) -> list:
        if self.awaiting_ms is not None and msg.time_boot_ms == self.awaiting_ms:
            self.awaiting_ms = None  # lockstep: this answers the latest sample, valid or not
        W = mav.MAV_SEVERITY_WARNING
        if msg.coordinate_frame not in SETPOINT_FRAMES:
            return self._text_limited("frame", W, f"Guided: frame {msg.coordinate_frame} ignored")
        if not velocity_yaw_rate_mask(msg.type_mask):
            return self._text_limited(
                "mask", W, f"Guided: type_mask 0x{msg.type_mask:04X} ignored, want 0x05E7"
            )
        if not (math.isfinite(msg.vx) and math.isfinite(msg.yaw_rate)):
            return self._text_limited("nan", W, "Guided: non-finite setpoint ignored")
        out: list = []
        if msg.vy != 0.0:
            out = self._text_limited("vy", mav.MAV_SEVERITY_INFO, "Guided: vy ignored (unicycle)")
        self.last_setpoint = (float(msg.yaw_rate), float(msg.vx))
        if not (self.armed and self.mode == tm.MODE_GUIDED):
            self.ignored_setpoints += 1
            return out
        self.setpoint = self.last_setpoint
        self.setpoint_ms = self.now_ms
        return out


def _is_int(v: float) -> bool:
    return math.isfinite(v) and v == int(v)
