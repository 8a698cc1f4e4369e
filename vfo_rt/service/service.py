"""`vfo-rt run`: the fixed-rate VFO control service between a firmware and ground stations.

Toward ground stations it is the rover (sys 1, comp 1, ArduPilot autopilot type, Rover mode
numbers); toward the firmware it is an onboard computer (comp 191) sending velocity setpoints.
The protocol cores (mission, parameters, commands, firmware side) are sans-IO; this module
glues them to the links, the clock and the scheduler table.

Driving state: `ctl` follows the active mission; `_ctl_live` says it has been stepped since its
last reset, so AUTO after HOLD (or after an odometry gap) resumes where it was instead of
starting over. Arming puts the firmware in GUIDED and arms it; disarming (by the operator, or
because the firmware disarmed, rebooted or dropped its link) puts it in HOLD and disarms it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import valid_origin
from vfo_rt.core.vfo import ControllerConfig, Limits, VfoController
from vfo_rt.io.clock import Clock, Deadlines, LoopStats, WallClock
from vfo_rt.io.links import Link
from vfo_rt.io.state_store import BackgroundSaver, StateStore
from vfo_rt.mavlink import firmware_side as fwe
from vfo_rt.mavlink import telemetry as tm
from vfo_rt.mavlink.commands import CommandServer, Result
from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.mission_server import MissionRejected, MissionServer
from vfo_rt.mavlink.param_server import ParamServer
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mavlink.types import Outgoing, Peer, statustext
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import Route, RouteError, RouteSettings, build_route
from vfo_rt.service.scheduler import Scheduler

log = logging.getLogger("vfo_rt.service.service")

MODE_MANUAL, MODE_HOLD, MODE_AUTO, MODE_GUIDED = 0, 4, 10, 15
MODE_NAMES = {MODE_MANUAL: "MANUAL", MODE_HOLD: "HOLD", MODE_AUTO: "AUTO", MODE_GUIDED: "GUIDED"}
ACCEPTED, DENIED, FAILED, UNSUPPORTED = (
    mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_FAILED, mav.MAV_RESULT_UNSUPPORTED)
COMPANION_COMPID = mav.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
SEV_INFO, SEV_WARN, SEV_CRIT = mav.MAV_SEVERITY_INFO, mav.MAV_SEVERITY_WARNING, mav.MAV_SEVERITY_CRITICAL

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
}
MIN_STREAM_INTERVAL_S = 0.002
STATS_REFRESH_S = 1.0  # the percentiles cost ~1 ms over the full window: not every tick
# NAMED_VALUE_FLOAT names streamed on request (times in ms, LOOP_OVR a count).
NAMED_VALUES = ("LOOP_P99", "TICK_P99", "LOOP_OVR", "ODOM_AGE")
ROUTE_PARAMS = frozenset({"VFO_KP", "VFO_ETA", "WP_SPEED", "WP_RADIUS"})  # change -> re-plan
CONTROLLER_PARAMS = frozenset({"VFO_K1", "VFO_PROFILE", "VFO_ACCEL_DEC", "VFO_YAW_TOL",
                               "VFO_WMAX", "VFO_VMAX", "VFO_TRACK_W", "VFO_WHEEL_MAX"})


@dataclass
class ServiceConfig:
    sysid: int = 1
    compid: int = 1
    rate_hz: float | None = None  # None: the VFO_RATE_HZ parameter
    clock: str = "wall"  # "wall" or "vehicle" (follow the firmware's time stamps)
    state_dir: Path | None = None  # None: nothing persisted
    fw_sysid: int = 1
    fw_compid: int = 1
    gcs_allow: frozenset[int] | None = None  # ground-station system ids allowed to write
    control_log: Path | None = None  # per-tick controller internals, JSON lines
    phase_lock: bool = True  # wall clock: place ticks just after odometry arrivals


@dataclass
class Counters:
    ticks: int = 0
    setpoints: int = 0
    odom_timeouts: int = 0
    gcs_msgs: int = 0
    gcs_refused: int = 0
    bad_frames: int = 0
    exceptions: int = 0


class Service:
    """The service's state and reactions; run() drives it, tests may call tick() directly."""

    def __init__(
        self,
        config: ServiceConfig,
        vehicle: Link,
        gcs: list[Link],
        clock: Clock | None = None,
        wall: Clock | None = None,
    ) -> None:
        self.cfg = config
        self.vehicle = vehicle
        self.gcs = list(gcs)
        self.wall = wall or WallClock()
        self.clock = clock or self.wall
        self.counters = Counters()
        self.params = ParamStore()
        self.store = StateStore(config.state_dir) if config.state_dir else None
        self._load_params()
        self._saver = BackgroundSaver(self.store) if self.store is not None else None
        self.rate_hz = float(config.rate_hz or self.params.get("VFO_RATE_HZ"))
        self.sysid = config.sysid
        self.fw = FirmwareSide(self.sysid, config.fw_sysid, config.fw_compid)
        self.missions = MissionServer(
            self.sysid, config.compid, self._validate_mission, self._replace_mission,
            on_clear=self._clear_mission, on_set_current=self._on_set_current_msg)
        self.param_server = ParamServer(self.params, self.sysid, config.compid)
        self.commands = CommandServer(self.sysid, config.compid, self)
        self.route: Route | None = None
        self.ctl: VfoController | None = None
        self.mode = MODE_HOLD
        self.armed = False
        self.mission_done = False
        self.odom_lost = False
        self._ctl_live = False  # ctl stepped since its last reset: resume, don't restart
        self._fresh_ctl = False  # firmware rebooted/reconnected: the next start resets ctl
        self._announce: str | None = None  # STATUSTEXT for the first driving tick
        self._mission_dirty = False
        self._saved_origin: tuple[float, float] | None = None
        self._answer_always = config.clock == "vehicle"  # lockstep waits for every answer
        self._odom_tmo = float(self.params.get("VFO_ODOM_TMO"))
        self._outbox: list[Outgoing] = []
        self._peer_link: dict[Peer, Link] = {}
        self._gcs_seen_wall: float | None = None
        self._gcs_lost = False
        self._veh_connected = False
        self._veh_ever_connected = False
        self._builders = self._make_builders()
        self._streams = dict(DEFAULT_STREAMS)
        self._stream_next: dict[int, float] = {}
        self._last_u = (0.0, 0.0)
        self._stepped_seq = -1
        self._reported_passes = 0
        self.stats = LoopStats(1.0 / self.rate_hz)
        self._stats_cache: dict[str, Any] = {}
        self._stats_at = -math.inf
        self.odom_age: deque[float] = deque(maxlen=65536)  # sample arrival -> setpoint, s
        self._cpu_mark = (time.monotonic(), time.process_time())
        self.cpu_share = 0.0
        self.deadlines: Deadlines | None = None
        self.phase_lock: Any = None  # the loop's PhaseLock, when running on the wall clock
        self.sched = Scheduler.bind(self)
        self._control_log = open(config.control_log, "a") if config.control_log else None  # noqa: SIM115
        self.params.add_listener(self._on_param)
        self._restore_mission()
        self.vehicle.on_connect = self._on_vehicle_connect

    # ---- persistence -------------------------------------------------------------------
    def _load_params(self) -> None:
        if self.store is None:
            return
        saved = self.store.load("params")
        if isinstance(saved, dict):
            for problem in self.params.load(saved):
                log.warning("stored parameters: %s", problem)

    def _persist(self, name: str, obj: Any) -> None:
        if self._saver is not None:
            self._saver.save(name, obj)

    def _restore_mission(self) -> None:
        if self.store is None:
            return
        saved = self.store.load("mission")
        if not isinstance(saved, dict):
            return
        try:
            origin = saved.get("origin")
            self._saved_origin = (float(origin[0]), float(origin[1])) if origin else None
            if self._saved_origin is not None and not valid_origin(*self._saved_origin):
                self._saved_origin = None  # a damaged state file: wait for the firmware's
            items = [MissionItem(**d) for d in saved.get("items", [])]
            current = int(saved.get("current", 0))
            route = self._validate_mission(items)
        except (TypeError, ValueError, IndexError, MissionRejected) as exc:
            log.warning("stored mission not restored: %s", exc)
            return
        self.missions.restore(items, current)
        if route.plan is not None:
            self._install_route(route, route.segment_of_seq(max(self.missions.current_seq, 1)) or 1)
            log.info("restored mission: %d way-points (mode HOLD, disarmed)", route.n_waypoints)

    def _save_mission(self) -> None:
        self._persist("mission", {"items": [asdict(i) for i in self.missions.mission],
                                  "current": self.missions.current_seq,
                                  "origin": self.fw.origin_latlon or self._saved_origin})

    # ---- mission -----------------------------------------------------------------------
    def _route_settings(self) -> RouteSettings:
        p = self.params.get
        return RouteSettings(kp=float(p("VFO_KP")), eta=float(p("VFO_ETA")),
                             u2_mps=float(p("WP_SPEED")), eps_m=float(p("WP_RADIUS")))

    def _controller_config(self) -> ControllerConfig:
        p = self.params.get
        return ControllerConfig(
            k1=float(p("VFO_K1")),
            profile="paper" if int(p("VFO_PROFILE")) == 0 else "decel",
            a_dec_mps2=float(p("VFO_ACCEL_DEC")),
            yaw_tol_rad=float(p("VFO_YAW_TOL")),
            limits=Limits(float(p("VFO_WMAX")), float(p("VFO_VMAX")),
                          float(p("VFO_TRACK_W")), float(p("VFO_WHEEL_MAX"))),
        )

    def _validate_mission(self, items: list[MissionItem]) -> Route:
        start = (self.fw.odom.x_m, self.fw.odom.y_m) if self.fw.odom else None
        # Before the firmware tells its origin, the one the mission was planned with stands in.
        origin = self.fw.origin_latlon or self._saved_origin
        try:
            return build_route(items, self._route_settings(), origin, start)
        except RouteError as exc:
            raise MissionRejected(exc.result, exc.message, exc.seq) from exc

    def _continuing(self) -> bool:
        """Is a mission under way (driving, or paused in HOLD / by an odometry gap)?"""
        return self.ctl is not None and self._ctl_live and not self.mission_done

    def _replace_mission(self, items: list[MissionItem], route: Route) -> int | None:
        """A complete, accepted upload: swap atomically. Under way, driving continues toward
        the current item of the new mission (the first way-point at or after the current seq,
        else its last way-point); otherwise the new mission starts from its first way-point."""
        seg = 1
        if route.plan is not None and self._continuing():
            seg = route.segment_of_seq(max(self.missions.current_seq, 1)) or route.plan.n
        self._install_route(route, seg, keep=self._continuing())
        self._mission_dirty = True
        n = route.n_waypoints
        d = route.plan.predicted_duration_s if route.plan else None
        text = f"Mission: {n} WP" + (f", predicted {d:.1f} s" if d is not None else "")
        self._outbox += statustext(SEV_INFO, text)
        # the mission server makes this item current
        return route.plan.waypoints[seg - 1].seq if route.plan is not None else None

    def _install_route(self, route: Route, segment: int = 1, keep: bool = False) -> None:
        """Make `route` active at way-point `segment`; keep=True carries the controller's
        driving state over (time, unwrapped yaw, way-points passed)."""
        if route.plan is None:
            self._clear_mission()
            self.route = route
            return
        if keep and self.ctl is not None:
            self.ctl.replace_plan(route.plan, segment)
        else:
            ctl = VfoController(route.plan, self._controller_config())  # may raise: before any change
            ctl.reset(segment)
            self.ctl = ctl
            self._ctl_live = False
            self.mission_done = False
        self.route = route
        self._reported_passes = len(self.ctl.status.passed)

    def _clear_mission(self) -> None:
        self._stop_driving("mission cleared")
        self.route = None
        self.ctl = None
        self._ctl_live = False
        self.mission_done = False
        self._mission_dirty = True

    def _replan(self, why: str) -> None:
        """Plan the active mission again (gains, speed, radius or origin changed)."""
        if self.route is None or self.route.plan is None:
            return
        try:
            route = self._validate_mission(list(self.route.items))
        except MissionRejected as exc:
            self._outbox += statustext(SEV_WARN, f"Re-plan failed: {exc.describe()}")
            return
        keep = self._continuing()
        seg = self.ctl.status.segment if keep and self.ctl else (
            route.segment_of_seq(max(self.missions.current_seq, 1)) or 1)
        self._install_route(route, seg, keep=keep)
        self._outbox += statustext(SEV_INFO, f"Re-planned after {why}")

    def _on_set_current_msg(self, seq: int) -> bool:
        return self.set_mission_current(seq)[0] == ACCEPTED

    def _set_current(self, seq: int) -> None:
        """Record way-point `seq` as current and tell the ground stations."""
        self.missions.set_current(seq)
        self._outbox.append(Outgoing(self._mission_current(), None))

    def _wp_seq(self, segment: int) -> int:
        assert self.route is not None and self.route.plan is not None
        return self.route.plan.waypoints[segment - 1].seq

    # ---- VehicleControl (used by CommandServer) -----------------------------------------
    def arm(self, force: bool) -> Result:
        if self.armed:
            return ACCEPTED, ""
        if not force:
            if self.fw.odom is None or self.odom_lost:
                return DENIED, "Arm: no odometry from the firmware"
            if not self.vehicle.connected:
                return DENIED, "Arm: firmware link down"
        self.armed = True
        self._send_vehicle(self.fw.engage(True, self.wall.now()))
        self._outbox += statustext(SEV_INFO, "Armed")
        return ACCEPTED, ""

    def disarm(self, force: bool) -> Result:
        was = self.armed
        self._disarm()
        if was:
            self._outbox += statustext(SEV_INFO, "Disarmed")
        return ACCEPTED, ""

    def _disarm(self, why: str | None = None) -> None:
        """Stop, then HOLD + disarm the firmware; also when we think it is disarmed already
        (an explicit disarm must reach a firmware a previous run left armed)."""
        if self.armed and why is not None:
            self._outbox += statustext(SEV_WARN, f"Disarmed: {why}")
        self.armed = False
        self._stop_driving("disarmed", quiet=True)
        odom = self.fw.odom
        if odom is not None:
            self.vehicle.send(self.fw.setpoint(0.0, 0.0, odom.time_boot_ms))
        self._send_vehicle(self.fw.engage(False, self.wall.now()))

    def set_mode(self, custom_mode: int) -> Result:
        if custom_mode not in (MODE_HOLD, MODE_AUTO, MODE_GUIDED):
            return DENIED, f"Mode {custom_mode} not supported (HOLD 4, AUTO 10, GUIDED 15)"
        if custom_mode == MODE_AUTO:
            if self.ctl is None:
                return DENIED, "AUTO: no mission"
            if self.mode != MODE_AUTO:
                self.mode = MODE_AUTO
                self._begin_auto()
            if self.armed and self.fw.want_mode is None:
                # The firmware left GUIDED by itself earlier; an explicit AUTO asks for it again.
                self._send_vehicle(self.fw.engage(True, self.wall.now()))
            return ACCEPTED, ""
        self._stop_driving(MODE_NAMES[custom_mode], quiet=True)
        self.mode = custom_mode
        return ACCEPTED, ""

    def mission_start(self, first_seq: int) -> Result:
        """MAV_CMD_MISSION_START: start at `first_seq` (0: the first way-point). A mission
        already running in AUTO is left alone unless another item is named, as ArduPilot does:
        MAVSDK sends AUTO and then MISSION_START, which must not start it a second time."""
        if self.ctl is None or self.route is None:
            return DENIED, "Mission start: no mission"
        if not self.armed:
            return DENIED, "Mission start: not armed"
        if (self.mode == MODE_AUTO and not self.mission_done
                and first_seq in (0, self.missions.current_seq)):
            return ACCEPTED, ""
        seg = self.route.segment_of_seq(max(first_seq, 1))
        if seg is None:
            return DENIED, f"Mission start: no way-point at or after item {first_seq}"
        self._restart_at(seg)
        self.mode = MODE_AUTO
        self._announce = "AUTO: mission started"
        return ACCEPTED, ""

    def set_mission_current(self, seq: int) -> Result:
        if self.route is None or self.ctl is None:
            return DENIED, "Set current: no mission"
        seg = self.route.segment_of_seq(max(seq, 1))
        if seg is None or seq >= len(self.missions.mission):
            return DENIED, f"Set current: no item {seq}"
        if self._ctl_live:
            self.ctl.set_segment(seg)  # from wherever the vehicle is, keeping time
        else:
            self.ctl.reset(seg)
        self._reported_passes = len(self.ctl.status.passed)
        self.mission_done = False
        self._set_current(self._wp_seq(seg))
        return ACCEPTED, ""

    def request_message(self, msg_id: int, dest: Peer) -> tuple[int, list[Outgoing]]:
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return ACCEPTED, [Outgoing(tm.autopilot_version(), dest)]
        if msg_id == mav.MAVLINK_MSG_ID_STATUSTEXT:
            return ACCEPTED, statustext(SEV_INFO, self.stats_text(), dest)
        builder = self._builders.get(msg_id)
        if builder is None:
            return UNSUPPORTED, []
        m = builder()
        if m is None:
            return FAILED, []
        return ACCEPTED, [Outgoing(x, dest) for x in (m if isinstance(m, list) else [m])]

    def set_message_interval(self, msg_id: int, interval_us: float) -> Result:
        if msg_id not in self._builders:
            # No STATUSTEXT: stations probe for streams by themselves (MAVSDK asks for
            # EXTENDED_SYS_STATE at connect), and the ACK already says UNSUPPORTED.
            return UNSUPPORTED, ""
        if interval_us == -1:
            self._streams[msg_id] = math.inf
        elif interval_us == 0:
            self._streams[msg_id] = DEFAULT_STREAMS.get(msg_id, math.inf)
        elif interval_us > 0 and math.isfinite(interval_us):
            self._streams[msg_id] = max(interval_us * 1e-6, MIN_STREAM_INTERVAL_S)
        else:
            return DENIED, "Bad message interval"
        self._stream_next.pop(msg_id, None)
        return ACCEPTED, ""

    # ---- driving state -----------------------------------------------------------------
    def _restart_at(self, seg: int) -> None:
        assert self.ctl is not None
        self.ctl.reset(seg)
        self._ctl_live = False
        self._fresh_ctl = False
        self._reported_passes = 0
        self.mission_done = False
        self._set_current(self._wp_seq(seg))

    def _begin_auto(self) -> None:
        """AUTO entered: restart a finished mission, resume one under way, else start it at
        the current item. Driving itself waits for arming and odometry."""
        assert self.ctl is not None and self.route is not None
        if self.mission_done:
            self._restart_at(1)
            self._announce = "AUTO: mission restarted"
        elif not self._ctl_live or self._fresh_ctl:
            # Not started yet, or the firmware rebooted since: its time base and the pose
            # the controller state was built on are gone. Keep the current item.
            self._restart_at(self.route.segment_of_seq(max(self.missions.current_seq, 1)) or 1)
            self._announce = "AUTO: mission started"
        else:
            self._announce = f"AUTO: resuming toward #{self._wp_seq(self.ctl.status.segment)}"

    def _stop_driving(self, why: str, quiet: bool = False) -> None:
        if self.mode == MODE_AUTO:
            self.mode = MODE_HOLD
            if not quiet:
                self._outbox += statustext(SEV_INFO, f"HOLD: {why}")
        self._last_u = (0.0, 0.0)

    @property
    def driving(self) -> bool:
        return (self.armed and self.mode == MODE_AUTO and self.ctl is not None
                and not self.mission_done)

    # ---- parameters --------------------------------------------------------------------
    def _on_param(self, name: str, value: Any) -> None:
        self._persist("params", self.params.snapshot())
        try:
            if name == "VFO_ODOM_TMO":
                self._odom_tmo = float(value)
            elif name in ROUTE_PARAMS:
                self._replan(f"{name} change")
            elif name in CONTROLLER_PARAMS and self.ctl is not None:
                self.ctl.set_config(self._controller_config())
        except Exception as exc:  # the value is stored already; say it is not in use
            self.counters.exceptions += 1
            log.exception("applying %s", name)
            self._outbox += statustext(SEV_WARN, f"{name} not applied: {exc}")

    # ---- links -------------------------------------------------------------------------
    def _on_vehicle_connect(self) -> None:
        # A link that comes back is not a reboot: the firmware's clock going backwards or its
        # heartbeat showing it disarmed say that (firmware events). Until then the mission
        # stays armed and resumes when odometry flows again.
        if self._veh_ever_connected:
            self._outbox += statustext(SEV_INFO, "Firmware link back")
        self._veh_ever_connected = self._veh_connected = True
        log.info("firmware link up: requesting streams at %g Hz", self.rate_hz)
        self._send_vehicle(self.fw.stream_requests(self.rate_hz))

    def _firmware_gone(self, why: str) -> None:
        """The firmware may have rebooted: no controller state survives, nor arming."""
        self._fresh_ctl = True
        if self.armed:
            self._disarm(why)

    def _on_fw_events(self) -> None:
        events, self.fw.events = self.fw.events, []
        for ev in events:
            if ev == fwe.EV_RESTARTED:
                self._outbox += statustext(SEV_WARN, "Firmware restarted")
                self._firmware_gone("firmware restarted")
            elif ev == fwe.EV_DISARMED and self.armed:
                self._disarm("firmware disarmed")
            elif ev == fwe.EV_ENGAGE_FAILED and self.armed:
                self._disarm("firmware refused GUIDED/arming")
            elif ev == fwe.EV_LEFT_GUIDED:
                self._stop_driving("firmware left GUIDED")
            elif ev == fwe.EV_ORIGIN:
                if self.route is not None and any(it.is_global for it in self.route.items[1:]):
                    if self._continuing():
                        self._outbox += statustext(SEV_WARN, "Firmware origin changed: AUTO "
                                                   "keeps the old one until HOLD")
                    else:
                        self._replan("origin change")
            elif ev == fwe.EV_ODOMETRY:
                self._send_vehicle(self.fw.slow_pose_streams())

    def _send_vehicle(self, msgs: list[Any]) -> None:
        for m in msgs:
            self.vehicle.send(m)

    def flush(self) -> None:
        if not self._outbox:
            return
        out, self._outbox = self._outbox, []
        for o in out:
            self._send_gcs(o)

    def _send_gcs(self, o: Outgoing) -> None:
        if o.dest is not None and o.dest in self._peer_link:
            self._peer_link[o.dest].send(o.msg)
        else:
            for link in self.gcs:
                link.send(o.msg)

    def read_links(self, wall_s: float) -> bool:
        """Drain every link (bounded) and dispatch. True when a new odometry sample came."""
        new_odom = False
        fw = self.fw
        for m in self.vehicle.poll(wall_s):
            if fw.handle(m, wall_s):
                new_odom = True
        if fw.events:
            self._on_fw_events()
        if fw.statustexts:
            for text in fw.statustexts:
                self._outbox += statustext(SEV_INFO, f"fw: {text}"[:50])
            fw.statustexts.clear()
        for link in self.gcs:
            for m in link.poll(wall_s):
                self._handle_gcs(m, link, wall_s)
        self.flush()
        return new_odom

    _WRITES = frozenset({
        "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT", "PARAM_SET", "COMMAND_LONG", "COMMAND_INT", "SET_MODE",
    })  # fmt: skip

    def _handle_gcs(self, m: Any, link: Link, wall_s: float) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            self.counters.bad_frames += 1
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src[0] == self.sysid and src[1] in (self.cfg.compid, COMPANION_COMPID):
            return  # our own messages echoed back
        self.counters.gcs_msgs += 1
        self._peer_link[src] = link
        if t == "HEARTBEAT":
            if m.type == mav.MAV_TYPE_GCS:
                self._gcs_seen_wall = wall_s
                if self._gcs_lost:
                    self._gcs_lost = False
                    self._outbox += statustext(SEV_INFO, "Ground station link back")
            return
        if t in self._WRITES and self.cfg.gcs_allow is not None and src[0] not in self.cfg.gcs_allow:
            self.counters.gcs_refused += 1
            return
        try:
            if t.startswith("MISSION_"):
                out = self.missions.handle(m, wall_s)
                if self._mission_dirty:
                    self._mission_dirty = False
                    self._save_mission()
                    out.append(Outgoing(self._mission_current(), None))
            elif t.startswith("PARAM_") or t == "FILE_TRANSFER_PROTOCOL":
                out = self.param_server.handle(m, wall_s)
            elif t in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
                out = self.commands.handle(m, wall_s)
            else:
                out = []
        except Exception:  # a protocol bug must not take the vehicle down
            self.counters.exceptions += 1
            log.exception("error handling %s", t)
            out = statustext(SEV_WARN, f"Internal error handling {t}", src)
        self._outbox += out

    # ---- scheduled jobs ----------------------------------------------------------------
    def job_control(self, loop_s: float, wall_s: float) -> None:
        """The hot path (every tick, up to 500 Hz): one controller step per new sample."""
        odom = self.fw.odom
        if odom is None:
            return
        age = wall_s - odom.wall_s
        ctl = self.ctl
        if (ctl is not None and self.armed and self.mode == MODE_AUTO and not self.mission_done
                and not self.odom_lost and age <= self._odom_tmo):
            seq = self.fw.odom_seq
            if seq != self._stepped_seq:
                self._stepped_seq = seq
                if self._announce is not None:
                    self._outbox += statustext(SEV_INFO, self._announce)
                    self._announce = None
                self._ctl_live = True
                u1, u2 = ctl.step(odom.t_s, odom.theta_rad, odom.x_m, odom.y_m)
                st = ctl.status
                if len(st.passed) != self._reported_passes or st.complete:
                    self._report_progress()
                    if self.mission_done:
                        u1 = u2 = 0.0
                self._last_u = (u1, u2)
                if self._control_log is not None:
                    self._log_tick(odom)
            else:
                u1, u2 = self._last_u  # no new sample: hold the command
        else:
            u1 = u2 = 0.0
            self._last_u = (0.0, 0.0)
        if self.armed or self._answer_always:
            self.vehicle.send(self.fw.setpoint(u1, u2, odom.time_boot_ms))
            self.counters.setpoints += 1
        self.odom_age.append(age)

    def _report_progress(self) -> None:
        ctl = self.ctl
        assert ctl is not None
        st = ctl.status
        while self._reported_passes < len(st.passed):
            _i, seq, t = st.passed[self._reported_passes]
            self._reported_passes += 1
            self._outbox.append(self.missions.item_reached_msg(seq))
            self._outbox += statustext(SEV_INFO, f"Reached waypoint #{seq} at {t:.2f} s")
            if self.route and self.route.plan and not st.final_stage:
                self._set_current(self._wp_seq(st.segment))
        if st.complete and not self.mission_done:
            self.mission_done = True
            self.mode = MODE_HOLD
            self._last_u = (0.0, 0.0)
            tn = st.passed[-1][2] if st.passed else float("nan")
            self._outbox += statustext(SEV_INFO, f"Mission complete: tau_N {tn:.2f} s")
            self._outbox.append(Outgoing(self._mission_current(), None))

    def _log_tick(self, odom: Any) -> None:
        st = self.ctl.status  # type: ignore[union-attr]
        self._control_log.write(json.dumps({  # type: ignore[union-attr]
            "t": odom.t_s, "theta": odom.theta_rad, "x": odom.x_m, "y": odom.y_m,
            "segment": st.segment, "theta_a": st.theta_a_rad, "e_norm": st.e_norm_m,
            "u1": st.u1_radps, "u2": st.u2_mps, "limit": st.limit,
        }) + "\n")

    def job_telemetry(self, loop_s: float, wall_s: float) -> None:
        builders = self._builders
        for msg_id, interval in self._streams.items():
            if interval == math.inf:
                continue
            due = self._stream_next.get(msg_id, 0.0)
            if wall_s < due:
                continue
            self._stream_next[msg_id] = wall_s + interval if wall_s - due > interval else due + interval
            m = builders[msg_id]()
            if m is None:
                continue
            for link in self.gcs:
                if isinstance(m, list):
                    for x in m:
                        link.send(x)
                else:
                    link.send(m)

    def job_protocols(self, loop_s: float, wall_s: float) -> None:
        self._outbox += self.missions.poll(wall_s)
        self._outbox += self.param_server.poll(wall_s)

    def job_failsafes(self, loop_s: float, wall_s: float) -> None:
        odom = self.fw.odom
        tmo = self._odom_tmo
        stale = odom is None or wall_s - odom.wall_s > tmo
        if stale and not self.odom_lost and odom is not None:
            self.odom_lost = True
            self.counters.odom_timeouts += 1
            self._last_u = (0.0, 0.0)
            self.vehicle.send(self.fw.setpoint(0.0, 0.0, odom.time_boot_ms))
            self._outbox += statustext(SEV_CRIT, f"Odometry lost (> {tmo:g} s): stopped")
        elif not stale and self.odom_lost:
            self.odom_lost = False
            if self.ctl is not None:
                self.ctl.resync()  # the rover may have moved and turned during the gap
            text = "Odometry back: resuming" if self.driving else "Odometry back"
            self._outbox += statustext(SEV_INFO, text)
        if (int(self.params.get("FS_GCS_ENABLE")) == 1 and self._gcs_seen_wall is not None
                and not self._gcs_lost
                and wall_s - self._gcs_seen_wall > float(self.params.get("FS_GCS_TIMEOUT"))):
            self._gcs_lost = True
            if self.mode == MODE_AUTO:
                self._stop_driving("ground station lost")

    def job_vehicle_upkeep(self, loop_s: float, wall_s: float) -> None:
        self.vehicle.send(self.fw.companion_heartbeat())
        self._send_vehicle(self.fw.upkeep(wall_s))
        if self.fw.events:
            self._on_fw_events()
        connected = self.vehicle.connected
        if self._veh_connected and not connected:
            # The odometry failsafe has stopped the controller; the firmware's guided timeout
            # stops the rover. Stay armed so the mission resumes when the link returns.
            self._outbox += statustext(SEV_WARN, "Firmware link lost: waiting for it")
        self._veh_connected = connected
        if connected and (self.fw.odom is None or self.odom_lost):
            # No odometry: (re)ask for the streams, e.g. after the firmware restarted.
            self._send_vehicle(self.fw.stream_requests(self.rate_hz))

    def job_loop_report(self, loop_s: float, wall_s: float) -> None:
        t, c = time.monotonic(), time.process_time()
        t0, c0 = self._cpu_mark
        self._cpu_mark = (t, c)
        if t > t0:
            self.cpu_share = (c - c0) / (t - t0)
        if self.counters.ticks > 0:
            log.info("%s, cpu %.1f%%", self.stats.line(), 100 * self.cpu_share)

    # ---- loop statistics for the operator -----------------------------------------------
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

    # ---- GCS messages ------------------------------------------------------------------
    def _make_builders(self) -> dict[int, Any]:
        return {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: self._nav_output,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_origin,
            mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: self._named_values,
        }

    def _time_ms(self) -> int:
        o = self.fw.odom
        return (o.time_boot_ms if o else 0) & 0xFFFFFFFF

    def _heartbeat(self) -> Any:
        return tm.heartbeat(self.mode, self.armed, self.odom_lost and self.armed)

    def _sys_status(self) -> Any:
        ok = not self.odom_lost and self.fw.odom is not None
        return tm.sys_status(ok, self.cpu_share, self.counters.bad_frames)

    def _local_position(self) -> Any:
        o = self.fw.odom
        return None if o is None else tm.local_position(
            self._time_ms(), o.x_m, o.y_m, o.theta_rad, self._last_u[1])

    def _attitude(self) -> Any:
        o = self.fw.odom
        return None if o is None else tm.attitude(self._time_ms(), o.theta_rad, self._last_u[0])

    def _origin(self) -> tuple[float, float] | None:
        if self.fw.origin_latlon is not None:
            return self.fw.origin_latlon
        if self._saved_origin is not None:
            return self._saved_origin
        items = self.missions.mission
        if items and items[0].is_global:
            return items[0].x, items[0].y
        return None

    def _global_position(self) -> Any:
        o, origin = self.fw.odom, self._origin()
        if o is None or origin is None:
            return None
        return tm.global_position(self._time_ms(), o.x_m, o.y_m, o.theta_rad, self._last_u[1],
                                  origin)

    def _home_position(self) -> Any:
        origin = self._origin()
        return None if origin is None else tm.home_position(self._time_ms(), origin)

    def _gps_origin(self) -> Any:
        origin = self._origin()
        return None if origin is None else tm.gps_origin(self._time_ms(), origin)

    def _mission_current(self) -> Any:
        if self.route is None or self.route.plan is None:
            state = None  # the mission server says "no mission"
        elif self.mission_done:
            state = mav.MISSION_STATE_COMPLETE
        elif self.driving:
            state = mav.MISSION_STATE_ACTIVE
        elif self._ctl_live:
            state = mav.MISSION_STATE_PAUSED
        else:
            state = mav.MISSION_STATE_NOT_STARTED
        return self.missions.mission_current_msg(0.0, state).msg

    def _nav_output(self) -> Any:
        if self.ctl is None or not self._ctl_live or self.route is None or self.route.plan is None:
            return None
        st = self.ctl.status
        o = self.fw.odom
        w = self.route.plan.waypoints[st.segment - 1]
        tgt = math.atan2(w.y_m - o.y_m, w.x_m - o.x_m) if o is not None else 0.0
        return tm.nav_controller_output(st.theta_a_rad, tgt, st.e_norm_m, st.xtrack_m)

    def _named_values(self) -> list[Any]:
        now = self.wall.now()
        s = self._stats(now)
        o = self.fw.odom
        age_ms = (now - o.wall_s) * 1e3 if o is not None else math.nan
        values = (s["err_p99_s"] * 1e3, s["tick_p99_s"] * 1e3, float(s["overruns"]), age_ms)
        return tm.named_values(self._time_ms(), NAMED_VALUES, values)

    # ---- the loop ----------------------------------------------------------------------
    def tick(self, loop_s: float, wall_s: float) -> None:
        """One control period: links, protocols, controller, setpoint, due telemetry."""
        self.counters.ticks += 1
        self.read_links(wall_s)
        self.sched.run(loop_s, wall_s)
        self.flush()

    def run(self, stop: Any = None, max_ticks: int | None = None) -> None:
        """Run until stop.is_set() (or max_ticks). Never raises for link trouble."""
        from vfo_rt.service import loop

        if self.cfg.clock == "vehicle":
            loop.run_vehicle_clock(self, stop, max_ticks)
        else:
            loop.run_wall(self, stop, max_ticks)

    def fds(self) -> list[int]:
        """File descriptors of every link, for select()."""
        fds = []
        for link in (self.vehicle, *self.gcs):
            fd = link.fileno()
            if fd is not None:
                fds.append(fd)
        return fds

    def close(self) -> None:
        for link in (self.vehicle, *self.gcs):
            link.close()
        if self._control_log is not None:
            self._control_log.close()
        if self._saver is not None:
            self._saver.close()


def default_state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "vfo-rt"


__all__ = ["Service", "ServiceConfig", "default_state_dir"]
