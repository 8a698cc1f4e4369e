"""The firmware side of the service, sans-IO: odometry in, setpoints and upkeep out.

Streams are negotiated (vfo_rt/mavlink/pose_streams.py): each request's COMMAND_ACK is read, a
refused rate falls back to one the firmware grants, retries are bounded and backed off, and the
sample rate actually received is measured (`rates`) and told to the operator (`stream_texts`).

Reads ODOMETRY (local NED) or LOCAL_POSITION_NED + ATTITUDE, whichever the firmware sends;
tracks the firmware's mode and armed state from its HEARTBEAT and COMMAND_ACKs; asks for the
streams it needs; and moves the firmware to the state the service wants (GUIDED + armed while
the service is armed, HOLD + disarmed otherwise) with bounded retries.

It commands that state only until the firmware reaches it. If the firmware leaves it later by
itself (pilot, failsafe, reboot) this side does not fight back: it reports an event in
`events` and the service decides (it disarms, or stops driving). Paper (x, y, theta) = NED
(north, east, yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import valid_origin
from vfo_rt.mavlink.other_controllers import OtherControllers
from vfo_rt.mavlink.pose_streams import Rates, StreamNegotiator

ROVER_HOLD, ROVER_GUIDED = 4, 15
SETPOINT_TYPE_MASK = 0x05E7  # ArduPilot Rover "velocity + yaw rate": vx, vy, yaw_rate used
COMMAND_RETRY_S = 0.5
ENGAGE_TRIES = 6  # arm/GUIDED attempts (3 s) before giving up; disarm/HOLD retries forever

# Events for the service (FirmwareSide.events).
EV_RESTARTED = "restarted"  # the firmware's clock went backwards: it rebooted
EV_DISARMED = "disarmed"  # it disarmed by itself after having armed for us
EV_LEFT_GUIDED = "left_guided"  # it left GUIDED by itself while armed for us
EV_ENGAGE_FAILED = "engage_failed"  # it refused, or never confirmed, arm/GUIDED (engage_result)
EV_ENGAGED = "engaged"  # it is armed and in GUIDED, as engage(True) asked
EV_ORIGIN = "origin"  # its local origin (GPS_GLOBAL_ORIGIN / HOME_POSITION) is new or changed
EV_ODOMETRY = "odometry"  # first ODOMETRY after a stream request: LPN/ATTITUDE can slow down
EV_HEARD = "heard"  # its first heartbeat: it is up (a serial link opens before it may talk)
EV_STREAMS = "streams"  # streams settled and the received rate measured (FirmwareSide.rates)

GLOBAL_POSITION_US = 2e5  # 5 Hz: only for GLOBAL_POSITION_INT relayed to ground stations
RENEGOTIATE_S = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)  # gaps between renegotiations without samples
ORIGIN_RETRY_S = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)  # GPS_GLOBAL_ORIGIN asked again while unknown
STALE_SAMPLES_S = 1.0  # no pose sample this long after settling: the streams are gone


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
        self._odometry_announced = False
        self._lpn: Any = None
        self._att: Any = None
        self.fw_mode: int | None = None
        self.fw_armed = False
        self.origin_latlon: tuple[float, float] | None = None
        self.global_pos: Any = None
        self.want_armed = False
        self.want_mode: int | None = None  # None: don't command the mode
        self.confirmed = True  # the firmware is in the wanted state (nothing to retry)
        self._tries = 0
        self._next_cmd_wall = 0.0
        self.statustexts: list[tuple[int, str]] = []  # firmware (severity, text) to relay
        self.stream_texts: list[str] = []  # the negotiation's report, the service's own words
        self.engage_result: int | None = None  # MAV_RESULT of the refusal; None: no answer
        self.events: list[str] = []  # EV_* for the service; it clears the list
        self.autopilot: int | None = None  # MAV_AUTOPILOT_* from its heartbeat
        self.streams = StreamNegotiator(fw_sysid, fw_compid)
        self._now_s = 0.0  # latest wall time seen (handle/upkeep): the service's stream calls
        self._time_known = False  # False: requests so far were stamped 0, shifted when it is
        self._last_sample_wall: float | None = None
        self._renegotiations = 0
        self._next_negotiation_s = 0.0
        self._restart_streams = False  # the firmware rebooted: negotiate again at upkeep
        self._origin_tries = 0
        self._next_origin_s: float | None = None
        self.others = OtherControllers(sysid, fw_sysid)  # another controller on this firmware
        self._setpoint = mav.MAVLink_set_position_target_local_ned_message(
            0, fw_sysid, fw_compid, mav.MAV_FRAME_BODY_NED, SETPOINT_TYPE_MASK,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    # ---- input -------------------------------------------------------------------------
    def handle(self, msg: Any, wall_s: float) -> bool:
        """Take one message from the firmware link. True when it produced a new odometry sample."""
        self.others.see(msg, wall_s)
        if msg.get_srcSystem() != self.fw_sysid:
            return False
        self._clock(wall_s)
        t = msg.get_type()
        if t == "ODOMETRY":
            if msg.frame_id != mav.MAV_FRAME_LOCAL_NED:
                return False  # other frames don't share the NED axes; LPN + ATTITUDE instead
            self.uses_odometry_msg = True
            if not self._odometry_announced:
                self._odometry_announced = True
                self.events.append(EV_ODOMETRY)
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
                if self.autopilot is None:
                    self.events.append(EV_HEARD)
                self.autopilot = int(msg.autopilot)
                self.fw_mode = int(msg.custom_mode)
                self.fw_armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self._check_drift()
        elif t == "COMMAND_ACK":
            self.handle_ack(msg)
        elif t == "PARAM_VALUE":
            self.streams.on_param(str(msg.param_id), float(msg.param_value), wall_s)
        elif t == "GPS_GLOBAL_ORIGIN":
            self._set_origin(msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif t == "HOME_POSITION" and self.origin_latlon is None:
            self._set_origin(msg.latitude * 1e-7, msg.longitude * 1e-7)
        elif t == "GLOBAL_POSITION_INT":
            self.global_pos = msg
        elif t == "STATUSTEXT":
            self.streams.on_text(str(msg.text))
            if len(self.statustexts) < 16:
                self.statustexts.append((int(msg.severity), str(msg.text)))
        return False

    def _set_origin(self, lat: float, lon: float) -> None:
        if not valid_origin(lat, lon):  # garbage or a pole: no frame to plan global missions in
            return
        if self.origin_latlon != (lat, lon):
            self.origin_latlon = (lat, lon)
            self.events.append(EV_ORIGIN)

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
        if self.odom is not None and t_ms <= self.odom.time_boot_ms:
            if t_ms == self.odom.time_boot_ms:
                return False  # the same instant again (e.g. LPN + ATTITUDE after ODOMETRY)
            # Time went backwards: the firmware rebooted. Take the new time base; the service
            # disarms, since a controller state from before means nothing now.
            self.events.append(EV_RESTARTED)
            self._restart_streams = True  # its stream settings died with it
        self._last_sample_wall = wall_s
        self._renegotiations = 0
        self.streams.on_sample(wall_s, int(t_ms))
        if self.streams.texts:
            self._relay_stream_texts()
        self.odom = Odometry(t_s, yaw, x, y, wall_s, int(t_ms))
        self.odom_seq += 1
        return True

    def handle_ack(self, msg: Any) -> None:
        """Believe an accepted arm/mode command before the next heartbeat confirms it; a refused
        arm/GUIDED ends the attempt at once (retrying a refusal only delays telling the pilot)."""
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            return  # the answer to someone else's command (e.g. one forwarded for a station)
        if msg.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.streams.on_ack(int(msg.result), self._now_s)
            return
        if msg.command == mav.MAV_CMD_REQUEST_MESSAGE:
            if msg.result == mav.MAV_RESULT_ACCEPTED and self._next_origin_s is not None:
                # the message itself should follow; never sooner than the back-off says
                self._next_origin_s = max(self._next_origin_s, self._now_s + 2.0)
            return
        if msg.command not in (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE):
            return
        if msg.result == mav.MAV_RESULT_ACCEPTED:
            if msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                self.fw_armed = self.want_armed
            elif self.want_mode is not None:
                self.fw_mode = self.want_mode
            if not self.confirmed and self._satisfied():
                self._confirm()
        elif (msg.result in (mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED,
                             mav.MAV_RESULT_UNSUPPORTED)
              and self.want_armed and not self.confirmed):
            self._give_up(int(msg.result))

    # ---- wanted state ------------------------------------------------------------------
    def _satisfied(self) -> bool:
        return self.fw_armed == self.want_armed and (
            self.want_mode is None or self.fw_mode == self.want_mode)

    def _check_drift(self) -> None:
        """After a heartbeat: confirm, or notice the firmware left the state it had reached."""
        if self._satisfied():
            self._confirm()
            return
        if not self.confirmed or not self.want_armed:
            return  # still being commanded (upkeep retries) / disarmed: nothing to fight for
        self.confirmed = True  # nothing to retry: the service is told and decides
        if not self.fw_armed:
            self.want_armed, self.want_mode = False, None
            self.events.append(EV_DISARMED)
        else:
            self.want_mode = None
            self.events.append(EV_LEFT_GUIDED)

    def _confirm(self) -> None:
        if not self.confirmed and self.want_armed:
            self.events.append(EV_ENGAGED)
        self.confirmed = True

    def _give_up(self, result: int | None = None) -> None:
        self.want_armed, self.want_mode = False, None
        self.confirmed = True
        self.engage_result = result
        self.events.append(EV_ENGAGE_FAILED)

    def engage(self, armed: bool, wall_s: float) -> list[Any]:
        """The service armed (GUIDED + armed wanted) or disarmed (HOLD + disarmed): the commands
        to send now; upkeep() repeats them until the firmware is there."""
        self.want_armed = armed
        self.want_mode = ROVER_GUIDED if armed else ROVER_HOLD
        self.confirmed = False
        self._tries = 0
        self._next_cmd_wall = wall_s + COMMAND_RETRY_S
        # Send both whatever we believe: a belief from a stale heartbeat costs one command.
        return [self.set_mode_cmd(self.want_mode),
                self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1 if armed else 0)]

    def upkeep(self, wall_s: float) -> list[Any]:
        """Commands that move the firmware toward the wanted state, at most every 0.5 s, and the
        stream negotiation's due requests."""
        self._clock(wall_s)
        out = self._stream_upkeep(wall_s)
        return out + self._engage_upkeep(wall_s)

    def _engage_upkeep(self, wall_s: float) -> list[Any]:
        if self.confirmed or wall_s < self._next_cmd_wall:
            return []
        if self._satisfied() and self.fw_mode is not None:
            self._confirm()
            return []
        self._tries += 1
        if self.want_armed and self._tries >= ENGAGE_TRIES:
            self._give_up()
            return []
        self._next_cmd_wall = wall_s + COMMAND_RETRY_S
        out: list[Any] = []
        if self.want_mode is not None and self.fw_mode != self.want_mode:
            out.append(self.set_mode_cmd(self.want_mode))
        if self.fw_armed != self.want_armed or self.fw_mode is None:
            out.append(self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1 if self.want_armed else 0))
        return out

    # ---- output ------------------------------------------------------------------------
    def setpoint(self, u1_radps: float, u2_mps: float, time_boot_ms: int) -> Any:
        """SET_POSITION_TARGET_LOCAL_NED, body frame, forward speed + yaw rate only.

        One message object is kept and refilled (every tick, up to 500 Hz: a new one costs
        three constructors): what this returns holds until the next call, and is sent at once."""
        m = self._setpoint
        m.time_boot_ms = time_boot_ms & 0xFFFFFFFF
        m.vx = u2_mps
        m.yaw_rate = u1_radps
        return m

    def stream_requests(self, rate_hz: float, wall_s: float | None = None) -> list[Any]:
        """The service wants pose streams at `rate_hz` (it asks on link-up and while odometry
        is missing). Negotiates the first time, when the rate changes, and again only when no
        sample has come since, at growing gaps (RENEGOTIATE_S): asking again cannot storm."""
        if wall_s is not None:
            self._clock(wall_s)
        now = self._now_s
        neg = self.streams
        if neg.reqs and rate_hz == neg.rate_hz and not self._restart_streams:
            if not neg.settled or now < self._next_negotiation_s:
                return []  # under way (upkeep drives it) / backing off
            if self._last_sample_wall is not None and now - self._last_sample_wall < STALE_SAMPLES_S:
                return []  # samples flow: nothing to ask
        return self._negotiate(rate_hz, now)

    def _clock(self, wall_s: float) -> None:
        if not self._time_known:
            self._time_known = True
            self.streams.shift(wall_s)
            self._next_negotiation_s += wall_s
            if self._next_origin_s is not None:
                self._next_origin_s += wall_s
        self._now_s = max(self._now_s, wall_s)

    def _negotiate(self, rate_hz: float, now: float) -> list[Any]:
        self._restart_streams = False
        self._odometry_announced = False  # a rebooted firmware may not have ODOMETRY
        self.uses_odometry_msg = False
        gap = RENEGOTIATE_S[min(self._renegotiations, len(RENEGOTIATE_S) - 1)]
        self._renegotiations += 1
        self._next_negotiation_s = now + gap
        us = 1e6 / rate_hz
        wanted = {mav.MAVLINK_MSG_ID_ODOMETRY: us, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: us,
                  mav.MAVLINK_MSG_ID_ATTITUDE: us,
                  mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: GLOBAL_POSITION_US}
        # ArduPilot refuses rates above its scheduler's: know its loop rate before it says no.
        ask = self.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        out = self.streams.start(rate_hz, now, wanted, ask_loop_rate=ask)
        self._origin_tries = 0
        self._next_origin_s = now
        return out + self._origin_request(now)

    def _origin_request(self, now: float) -> list[Any]:
        if self._next_origin_s is None or now < self._next_origin_s:
            return []
        if self.origin_latlon is not None:
            self._next_origin_s = None
            return []
        gap = ORIGIN_RETRY_S[min(self._origin_tries, len(ORIGIN_RETRY_S) - 1)]
        self._origin_tries += 1
        self._next_origin_s = now + gap
        return [self._command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)]

    def _stream_upkeep(self, wall_s: float) -> list[Any]:
        if self._restart_streams and self.streams.rate_hz > 0:
            return self._negotiate(self.streams.rate_hz, wall_s)
        out = self.streams.poll(wall_s) + self._origin_request(wall_s)
        if self.streams.texts:
            self._relay_stream_texts()
        return out

    def _relay_stream_texts(self) -> None:
        texts, self.streams.texts = self.streams.texts, []
        self.stream_texts += texts
        self.events.append(EV_STREAMS)

    @property
    def rates(self) -> Rates | None:
        """The pose sample rate measured (firmware clock, wall clock, their ratio), or None."""
        return self.streams.rates

    def min_odometry_timeout_s(self) -> float | None:
        """Three wall-clock sample periods: a shorter odometry timeout trips on every gap."""
        r = self.streams.rates
        return 3.0 / r.wall_hz if r is not None and r.wall_hz > 0 else None

    def slow_pose_streams(self) -> list[Any]:
        """ODOMETRY arrives, so LPN + ATTITUDE at the loop rate would only load the link:
        back to the firmware's default intervals (0 = default)."""
        return self.streams.defaults(
            (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE), self._now_s)

    def companion_heartbeat(self) -> Any:
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
        )

    def set_mode_cmd(self, mode: int) -> Any:
        return self._command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def _command(self, cmd: int, p1: float = 0, p2: float = 0, p3: float = 0) -> Any:
        return mav.MAVLink_command_long_message(
            self.fw_sysid, self.fw_compid, cmd, 0, p1, p2, p3, 0, 0, 0, 0
        )

    @property
    def ready(self) -> bool:
        return self.fw_armed and self.fw_mode == ROVER_GUIDED
