"""The telemetry streams toward ground stations: which message every how often, what builds
it, and the ground station's say over it (MAV_CMD_SET_MESSAGE_INTERVAL, REQUEST_MESSAGE).

Builders read the service's state (through `Source`) and return a message, a list of them,
or None when there is nothing to say yet (no odometry, no origin).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import Clock, LoopStats
from vfo_rt.io.links import Link
from vfo_rt.mavlink import telemetry as tm
from vfo_rt.mavlink.commands import Result
from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.mission_server import MissionServer
from vfo_rt.mavlink.types import Outgoing, Peer, statustext
from vfo_rt.service.driving import Driving

ACCEPTED, DENIED, FAILED, UNSUPPORTED = (
    mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED, mav.MAV_RESULT_UNSUPPORTED)

# Default GCS stream intervals, s (changeable with MAV_CMD_SET_MESSAGE_INTERVAL).
DEFAULT_STREAMS: dict[int, float] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    mav.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 0.2,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
    mav.MAVLINK_MSG_ID_FENCE_STATUS: 1.0,  # only while a fence is stored
}
MIN_STREAM_INTERVAL_S = 0.002
STATS_REFRESH_S = 1.0  # the percentiles cost ~1 ms over the full window: not every tick
# NAMED_VALUE_FLOAT names streamed on request (times in ms, LOOP_OVR a count).
NAMED_VALUES = ("LOOP_P99", "TICK_P99", "LOOP_OVR", "ODOM_AGE")


class _Counters(Protocol):
    bad_frames: int


class Source(Protocol):
    """What the builders read (the service)."""

    fw: FirmwareSide
    drive: Driving
    missions: MissionServer
    route: Any  # Route | None
    ctl: Any  # VfoController | None
    counters: _Counters
    cpu_share: float
    last_u: tuple[float, float]  # the latest command (rad/s, m/s)
    saved_origin: tuple[float, float] | None  # the stored mission's origin
    forwarder: Any  # router.Forwarder: .battery, the autopilot's SYS_STATUS battery fields
    fence: Any  # mission.fence.Fence
    fence_enabled: bool
    fence_breach: str | None

    def fence_status_msg(self) -> Any | None: ...


class Streams:
    def __init__(self, src: Source, gcs: list[Link], wall: Clock, stats: LoopStats) -> None:
        self.src = src
        self.gcs = gcs
        self.wall = wall
        self.stats = stats
        self.builders: dict[int, Callable[[], Any]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position,
            mav.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position,
            mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: self.nav_output,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self.mission_current,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self.gps_origin,
            mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: self.named_values,
            mav.MAVLINK_MSG_ID_FENCE_STATUS: self.src.fence_status_msg,
        }
        self.intervals = dict(DEFAULT_STREAMS)  # s; inf: off
        self._next: dict[int, float] = {}
        self._due_s = -math.inf  # the earliest stream's next time: the job's quick way out
        self._stats_cache: dict[str, Any] = {}
        self._stats_at = -math.inf

    # ---- the job and the ground station's requests
    def job_telemetry(self, loop_s: float, wall_s: float) -> None:
        if wall_s < self._due_s:
            return  # (the job runs at 50 Hz, the fastest default stream at 10 Hz)
        builders = self.builders
        nxt = self._next
        earliest = math.inf
        for msg_id, interval in self.intervals.items():
            if interval == math.inf:
                continue
            due = nxt.get(msg_id, 0.0)
            if wall_s < due:
                earliest = min(earliest, due)
                continue
            due = nxt[msg_id] = wall_s + interval if wall_s - due > interval else due + interval
            earliest = min(earliest, due)
            m = builders[msg_id]()
            if m is None:
                continue
            for link in self.gcs:
                if isinstance(m, list):
                    for x in m:
                        link.send(x)
                else:
                    link.send(m)
        self._due_s = earliest

    def request_message(self, msg_id: int, dest: Peer) -> tuple[int, list[Outgoing]]:
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return ACCEPTED, [Outgoing(tm.autopilot_version(), dest)]
        if msg_id == mav.MAVLINK_MSG_ID_STATUSTEXT:
            return ACCEPTED, statustext(mav.MAV_SEVERITY_INFO, self.stats_text(), dest)
        builder = self.builders.get(msg_id)
        if builder is None:
            return UNSUPPORTED, []
        m = builder()
        if m is None:
            return FAILED, []
        return ACCEPTED, [Outgoing(x, dest) for x in (m if isinstance(m, list) else [m])]

    def set_message_interval(self, msg_id: int, interval_us: float) -> Result:
        if msg_id not in self.builders:
            # No STATUSTEXT: stations probe for streams by themselves (MAVSDK asks for
            # EXTENDED_SYS_STATE at connect), and the ACK already says UNSUPPORTED.
            return UNSUPPORTED, ""
        if interval_us == -1:
            self.intervals[msg_id] = math.inf
        elif interval_us == 0:
            self.intervals[msg_id] = DEFAULT_STREAMS.get(msg_id, math.inf)
        elif interval_us > 0 and math.isfinite(interval_us):
            self.intervals[msg_id] = max(interval_us * 1e-6, MIN_STREAM_INTERVAL_S)
        else:
            return DENIED, "Bad message interval"
        self._next.pop(msg_id, None)
        self._due_s = -math.inf
        return ACCEPTED, ""

    # ---- loop statistics for the operator
    def _stats(self, wall_s: float) -> dict[str, Any]:
        if wall_s - self._stats_at >= STATS_REFRESH_S:
            self._stats_at = wall_s
            self._stats_cache = self.stats.summary()
        return self._stats_cache

    def stats_text(self) -> str:
        """One STATUSTEXT (<= 50 chars): deadline error p99, tick time p99, overruns."""
        s = self.stats.summary()
        return (f"Loop err p99 {s['err_p99_s'] * 1e3:.2f}ms tick p99 "
                f"{s['tick_p99_s'] * 1e3:.2f}ms ovr {s['overruns']}")

    # ---- builders
    def _time_ms(self) -> int:
        o = self.src.fw.odom
        return (o.time_boot_ms if o else 0) & 0xFFFFFFFF

    def heartbeat(self) -> Any:
        d = self.src.drive
        return tm.heartbeat(d.mode, d.armed, d.odom_lost and d.armed)

    def sys_status(self) -> Any:
        s = self.src
        ok = not s.drive.odom_lost and s.fw.odom is not None
        fence = None if s.fence.empty else (s.fence_enabled, s.fence_breach is not None)
        return tm.sys_status(ok, s.cpu_share, s.counters.bad_frames,
                             battery=s.forwarder.battery,  # the autopilot's battery, merged
                             fence=fence)

    def local_position(self) -> Any:
        o = self.src.fw.odom
        return None if o is None else tm.local_position(
            self._time_ms(), o.x_m, o.y_m, o.theta_rad, self.src.last_u[1])

    def attitude(self) -> Any:
        o = self.src.fw.odom
        return None if o is None else tm.attitude(self._time_ms(), o.theta_rad,
                                                  self.src.last_u[0])

    def origin(self) -> tuple[float, float] | None:
        s = self.src
        if s.fw.origin_latlon is not None:
            return s.fw.origin_latlon
        if s.saved_origin is not None:
            return s.saved_origin
        items = s.missions.mission
        if items and items[0].is_global:
            return items[0].x, items[0].y
        return None

    def global_position(self) -> Any:
        o, origin = self.src.fw.odom, self.origin()
        if o is None or origin is None:
            return None
        return tm.global_position(self._time_ms(), o.x_m, o.y_m, o.theta_rad,
                                  self.src.last_u[1], origin)

    def home_position(self) -> Any:
        origin = self.origin()
        return None if origin is None else tm.home_position(self._time_ms(), origin)

    def gps_origin(self) -> Any:
        origin = self.origin()
        return None if origin is None else tm.gps_origin(self._time_ms(), origin)

    def mission_current(self) -> Any:
        s, d = self.src, self.src.drive
        if s.route is None or s.route.plan is None:
            state = None  # the mission server says "no mission"
        elif d.mission_done:
            state = mav.MISSION_STATE_COMPLETE
        elif d.driving:
            state = mav.MISSION_STATE_ACTIVE
        elif d.stepped:
            state = mav.MISSION_STATE_PAUSED
        else:
            state = mav.MISSION_STATE_NOT_STARTED
        return s.missions.mission_current_msg(0.0, state).msg

    def nav_output(self) -> Any:
        s = self.src
        if s.ctl is None or not s.drive.stepped or s.route is None or s.route.plan is None:
            return None
        st = s.ctl.status
        o = s.fw.odom
        w = s.route.plan.waypoints[st.segment - 1]
        tgt = math.atan2(w.y_m - o.y_m, w.x_m - o.x_m) if o is not None else 0.0
        return tm.nav_controller_output(st.theta_a_rad, tgt, st.e_norm_m, st.xtrack_m)

    def named_values(self) -> list[Any]:
        now = self.wall.now()
        s = self._stats(now)
        o = self.src.fw.odom
        age_ms = (now - o.wall_s) * 1e3 if o is not None else math.nan
        values = (s["err_p99_s"] * 1e3, s["tick_p99_s"] * 1e3, float(s["overruns"]), age_ms)
        return tm.named_values(self._time_ms(), NAMED_VALUES, values)
