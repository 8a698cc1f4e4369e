"""`vfo-rt run`: the fixed-rate VFO control service between a firmware and ground stations.

Toward ground stations it is the rover (sys 1, comp 1, ArduPilot autopilot type, Rover mode
numbers); toward the firmware it is an onboard computer (comp 191) sending velocity setpoints.
The protocol cores (mission, parameters, commands, firmware side) are sans-IO; this module
glues them to the links, the clock and the scheduler table.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.clock import Clock, Deadlines, LoopStats, WallClock
from vfo_rt.commands import CommandServer, Result
from vfo_rt.controller import LIMIT_NONE, ControllerConfig, Limits, VfoController
from vfo_rt.firmware import FirmwareSide
from vfo_rt.geo import ned_to_latlon
from vfo_rt.links import Link
from vfo_rt.mission import MissionItem
from vfo_rt.mission_protocol import MissionRejected, MissionServer
from vfo_rt.param_protocol import ParamServer
from vfo_rt.params import ParamStore
from vfo_rt.protocol_types import Outgoing, Peer, statustext
from vfo_rt.route import Route, RouteError, RouteSettings, build_route
from vfo_rt.scheduler import Scheduler
from vfo_rt.state_store import StateStore

log = logging.getLogger("vfo_rt.service")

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
    stats_interval_s: float = 10.0


@dataclass
class Counters:
    ticks: int = 0
    setpoints: int = 0
    odom_timeouts: int = 0
    gcs_msgs: int = 0
    gcs_refused: int = 0
    bad_frames: int = 0
    exceptions: int = 0
    extra: dict[str, int] = field(default_factory=dict)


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
        self.driving_started = False
        self.mission_done = False
        self.odom_lost = False
        self._outbox: list[Outgoing] = []
        self._peer_link: dict[Peer, Link] = {}
        self._gcs_seen_wall: float | None = None
        self._gcs_lost = False
        self._streams = dict(DEFAULT_STREAMS)
        self._stream_next: dict[int, float] = {}
        self._last_u = (0.0, 0.0)
        self._last_odom_seq = 0
        self._reported_passes = 0
        self.stats = LoopStats(1.0 / self.rate_hz)
        self.odom_age: deque[float] = deque(maxlen=65536)  # sample arrival -> setpoint, s
        self._cpu_mark = (time.monotonic(), time.process_time())
        self.cpu_share = 0.0
        self.deadlines: Deadlines | None = None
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

    def _restore_mission(self) -> None:
        if self.store is None:
            return
        saved = self.store.load("mission")
        if not isinstance(saved, dict):
            return
        try:
            items = [MissionItem(**d) for d in saved.get("items", [])]
            route = self._validate_mission(items)
        except (TypeError, MissionRejected) as exc:
            log.warning("stored mission not restored: %s", exc)
            return
        self.missions.restore(items, int(saved.get("current", 0)))
        self._install_route(route)
        log.info("restored mission: %d way-points (mode HOLD, disarmed)", route.n_waypoints)

    def _save_mission(self) -> None:
        if self.store is not None:
            self.store.save("mission", {"items": [asdict(i) for i in self.missions.mission],
                                        "current": self.missions.current_seq})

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
        try:
            return build_route(items, self._route_settings(), self.fw.origin_latlon, start)
        except RouteError as exc:
            raise MissionRejected(exc.result, exc.message, exc.seq) from exc

    def _replace_mission(self, items: list[MissionItem], route: Route) -> None:
        """A complete, accepted upload: swap atomically; driving continues toward the current
        item of the new mission."""
        self._install_route(route)
        self._save_after_replace = True
        n = route.n_waypoints
        d = route.plan.predicted_duration_s if route.plan else None
        text = f"Mission: {n} WP" + (f", predicted {d:.1f} s" if d is not None else "")
        self._outbox += statustext(SEV_INFO, text)

    def _install_route(self, route: Route) -> None:
        self.route = route
        if route.plan is None:
            self.ctl = None
            self._stop_driving("mission cleared")
            return
        cur = route.segment_of_seq(max(self.missions.current_seq, 1)) or 1
        if self.ctl is not None and self.driving_started and not self.mission_done:
            self.ctl.replace_plan(route.plan, cur)
        else:
            self.ctl = VfoController(route.plan, self._controller_config())
            self.ctl.reset(cur)
            self.driving_started = False
        self._reported_passes = len(self.ctl.status.passed)

    def _clear_mission(self) -> None:
        self.route = None
        self.ctl = None
        self._stop_driving("mission cleared")
        self._save_after_replace = True

    def _on_set_current_msg(self, seq: int) -> bool:
        return self.set_mission_current(seq)[0] == ACCEPTED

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
        if self.armed:
            self.armed = False
            self._stop_driving("disarmed")
            self._send_vehicle(self.fw.engage(False, self.wall.now()))
            self._outbox += statustext(SEV_INFO, "Disarmed")
        return ACCEPTED, ""

    def set_mode(self, custom_mode: int) -> Result:
        if custom_mode not in (MODE_HOLD, MODE_AUTO, MODE_GUIDED):
            return DENIED, f"Mode {custom_mode} not supported (HOLD 4, AUTO 10, GUIDED 15)"
        if custom_mode == MODE_AUTO:
            if self.ctl is None:
                return DENIED, "AUTO: no mission"
            if self.mode != MODE_AUTO:
                self.mode = MODE_AUTO
                self._begin_auto(restart=self.mission_done)
            return ACCEPTED, ""
        if self.mode == MODE_AUTO:
            self._stop_driving(f"mode {MODE_NAMES[custom_mode]}")
        self.mode = custom_mode
        return ACCEPTED, ""

    def mission_start(self, first_seq: int) -> Result:
        if self.ctl is None or self.route is None:
            return DENIED, "Mission start: no mission"
        if not self.armed:
            return DENIED, "Mission start: not armed"
        seg = self.route.segment_of_seq(max(first_seq, 1))
        if seg is None:
            return DENIED, f"Mission start: no way-point at or after item {first_seq}"
        self._set_segment(seg)
        self.mode = MODE_AUTO
        self._begin_auto(restart=True, segment=seg)
        return ACCEPTED, ""

    def set_mission_current(self, seq: int) -> Result:
        if self.route is None or self.ctl is None:
            return DENIED, "Set current: no mission"
        seg = self.route.segment_of_seq(max(seq, 1))
        if seg is None or seq >= len(self.missions.mission):
            return DENIED, f"Set current: no item {seq}"
        self._set_segment(seg)
        if self.driving_started:
            self.ctl.set_segment(seg)
            self.mission_done = False
        else:
            self.ctl.reset(seg)
        return ACCEPTED, ""

    def request_message(self, msg_id: int, dest: Peer) -> tuple[int, list[Outgoing]]:
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return ACCEPTED, [Outgoing(self._autopilot_version(), dest)]
        if msg_id == mav.MAVLINK_MSG_ID_PROTOCOL_VERSION:
            return UNSUPPORTED, []
        builder = self._builders().get(msg_id)
        if builder is None:
            return UNSUPPORTED, []
        m = builder()
        return (ACCEPTED, [Outgoing(m, dest)]) if m is not None else (FAILED, [])

    def set_message_interval(self, msg_id: int, interval_us: float) -> Result:
        if msg_id not in self._builders():
            return UNSUPPORTED, f"Stream {msg_id} not available"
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
    def _set_segment(self, seg: int) -> None:
        assert self.route is not None and self.route.plan is not None
        seq = self.route.plan.waypoints[seg - 1].seq
        self._outbox += self.missions.set_current(seq)

    def _begin_auto(self, restart: bool, segment: int | None = None) -> None:
        assert self.ctl is not None
        if restart or not self.driving_started:
            seg = segment or self.route.segment_of_seq(max(self.missions.current_seq, 1)) or 1
            if self.mission_done and segment is None:
                seg = 1
                self._set_segment(1)
            self.ctl.reset(seg)
            self._reported_passes = 0
        self.mission_done = False
        self.driving_started = False  # becomes True on the first driving tick
        self._outbox += statustext(SEV_INFO, "AUTO: mission started")

    def _stop_driving(self, why: str) -> None:
        if self.mode == MODE_AUTO:
            self.mode = MODE_HOLD
            self._outbox += statustext(SEV_INFO, f"HOLD: {why}")
        self._last_u = (0.0, 0.0)

    @property
    def driving(self) -> bool:
        return (self.armed and self.mode == MODE_AUTO and self.ctl is not None
                and not self.mission_done)

    # ---- parameters --------------------------------------------------------------------
    def _on_param(self, name: str, value: Any) -> None:
        if self.store is not None:
            self.store.save("params", self.params.snapshot())
        if name in ("VFO_KP", "VFO_ETA", "WP_SPEED", "WP_RADIUS") and self.route is not None:
            try:  # re-plan the mission with the new gains
                route = self._validate_mission(list(self.route.items))
            except MissionRejected as exc:
                self._outbox += statustext(SEV_WARN, f"Re-plan failed: {exc.describe()}")
            else:
                self._install_route(route)
                self._outbox += statustext(SEV_INFO, f"Re-planned after {name} change")
        elif self.ctl is not None:
            self.ctl.set_config(self._controller_config())

    # ---- links -------------------------------------------------------------------------
    def _on_vehicle_connect(self) -> None:
        log.info("firmware link up: requesting streams at %g Hz", self.rate_hz)
        self._send_vehicle(self.fw.stream_requests(self.rate_hz))

    def _send_vehicle(self, msgs: list[Any]) -> None:
        for m in msgs:
            self.vehicle.send(m)

    def _flush(self) -> None:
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
        for m in self.vehicle.poll(wall_s):
            t = m.get_type()
            if t == "COMMAND_ACK":
                self.fw.handle_ack(m)
            elif self.fw.handle(m, wall_s):
                new_odom = True
        if self.fw.statustexts:
            for text in self.fw.statustexts:
                self._outbox += statustext(SEV_INFO, f"fw: {text}"[:50])
            self.fw.statustexts.clear()
        for link in self.gcs:
            for m in link.poll(wall_s):
                self._handle_gcs(m, link, wall_s)
        self._flush()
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
                if getattr(self, "_save_after_replace", False):
                    self._save_after_replace = False
                    self._save_mission()
            elif t.startswith("PARAM_") or t == "FILE_TRANSFER_PROTOCOL":
                out = self.param_server.handle(m, wall_s)
            elif t in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
                out = self.commands.handle(m, wall_s)
            elif t == "REQUEST_DATA_STREAM":
                out = []
            else:
                out = []
        except Exception:  # a protocol bug must not take the vehicle down
            self.counters.exceptions += 1
            log.exception("error handling %s", t)
            out = statustext(SEV_WARN, f"Internal error handling {t}", src)
        self._outbox += out

    # ---- scheduled jobs ----------------------------------------------------------------
    def job_control(self, loop_s: float, wall_s: float) -> None:
        odom = self.fw.odom
        if odom is None:
            return
        fresh = odom.wall_s
        if self.driving and not self.odom_lost:
            ctl = self.ctl
            assert ctl is not None
            if not self.driving_started:
                self.driving_started = True
            u1, u2 = ctl.step(odom.t_s, odom.theta_rad, odom.x_m, odom.y_m)
            self._report_progress()
        else:
            u1 = u2 = 0.0
        self._last_u = (u1, u2)
        if self.armed or self.cfg.clock == "vehicle":
            # In lockstep the firmware waits for an answer to every sample, so answer always.
            self.vehicle.send(self.fw.setpoint(u1, u2, odom.time_boot_ms))
            self.counters.setpoints += 1
        self.odom_age.append(wall_s - fresh)
        if self._control_log is not None and self.ctl is not None and self.driving:
            self._log_tick(odom)

    def _report_progress(self) -> None:
        ctl = self.ctl
        assert ctl is not None
        st = ctl.status
        while self._reported_passes < len(st.passed):
            _i, seq, t = st.passed[self._reported_passes]
            self._reported_passes += 1
            self._outbox.append(self.missions.item_reached_msg(seq))
            self._outbox += statustext(SEV_INFO, f"Reached waypoint #{seq} at {t:.2f} s")
            nxt = st.segment
            if self.route and self.route.plan and not st.final_stage:
                self._outbox += self.missions.set_current(self.route.plan.waypoints[nxt - 1].seq)
        if st.complete and not self.mission_done:
            self.mission_done = True
            self.mode = MODE_HOLD
            self._last_u = (0.0, 0.0)
            tn = st.passed[-1][2] if st.passed else float("nan")
            self._outbox += statustext(SEV_INFO, f"Mission complete: tau_N {tn:.2f} s")
        self._flush()

    def _log_tick(self, odom: Any) -> None:
        st = self.ctl.status  # type: ignore[union-attr]
        import json

        self._control_log.write(json.dumps({  # type: ignore[union-attr]
            "t": odom.t_s, "theta": odom.theta_rad, "x": odom.x_m, "y": odom.y_m,
            "segment": st.segment, "theta_a": st.theta_a_rad, "e_norm": st.e_norm_m,
            "u1": st.u1_radps, "u2": st.u2_mps, "limit": st.limit,
        }) + "\n")

    def job_telemetry(self, loop_s: float, wall_s: float) -> None:
        builders = self._builders()
        for msg_id, interval in self._streams.items():
            if not math.isfinite(interval):
                continue
            due = self._stream_next.get(msg_id, 0.0)
            if wall_s < due:
                continue
            self._stream_next[msg_id] = wall_s + interval if wall_s - due > interval else due + interval
            m = builders[msg_id]()
            if m is not None:
                for link in self.gcs:
                    link.send(m)

    def job_protocols(self, loop_s: float, wall_s: float) -> None:
        self._outbox += self.missions.poll(wall_s)
        self._outbox += self.param_server.poll(wall_s)
        self._flush()

    def job_failsafes(self, loop_s: float, wall_s: float) -> None:
        odom = self.fw.odom
        tmo = float(self.params.get("VFO_ODOM_TMO"))
        stale = odom is None or wall_s - odom.wall_s > tmo
        if stale and not self.odom_lost and odom is not None:
            self.odom_lost = True
            self.counters.odom_timeouts += 1
            self._last_u = (0.0, 0.0)
            self.vehicle.send(self.fw.setpoint(0.0, 0.0, odom.time_boot_ms))
            self._outbox += statustext(SEV_CRIT, f"Odometry lost (> {tmo:g} s): stopped")
        elif not stale and self.odom_lost:
            self.odom_lost = False
            self._outbox += statustext(SEV_INFO, "Odometry back: resuming")
        if (int(self.params.get("FS_GCS_ENABLE")) == 1 and self._gcs_seen_wall is not None
                and not self._gcs_lost
                and wall_s - self._gcs_seen_wall > float(self.params.get("FS_GCS_TIMEOUT"))):
            self._gcs_lost = True
            if self.mode == MODE_AUTO:
                self._stop_driving("ground station lost")
        self._flush()

    def job_vehicle_upkeep(self, loop_s: float, wall_s: float) -> None:
        self.vehicle.send(self.fw.companion_heartbeat())
        self._send_vehicle(self.fw.upkeep(wall_s))
        if self.fw.odom is None or self.odom_lost:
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

    # ---- GCS messages ------------------------------------------------------------------
    def _builders(self) -> dict[int, Any]:
        return {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: self._nav_output,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: lambda: self.missions.mission_current_msg(0.0).msg,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_origin,
        }

    def _time_ms(self) -> int:
        o = self.fw.odom
        return (o.time_boot_ms if o else 0) & 0xFFFFFFFF

    def _heartbeat(self) -> Any:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == MODE_AUTO:
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.odom_lost and self.armed:
            state = mav.MAV_STATE_CRITICAL
        else:
            state = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, state, 3)

    def _sys_status(self) -> Any:
        sensors = mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_GPS
        health = 0 if self.odom_lost or self.fw.odom is None else sensors
        load = int(min(1000, self.cpu_share * 1000))
        return mav.MAVLink_sys_status_message(sensors, sensors, health, load, 0, -1, -1, 0,
                                              self.counters.bad_frames & 0xFFFF, 0, 0, 0, 0)

    def _local_position(self) -> Any:
        o = self.fw.odom
        if o is None:
            return None
        u1, u2 = self._last_u
        return mav.MAVLink_local_position_ned_message(
            self._time_ms(), o.x_m, o.y_m, 0.0, u2 * math.cos(o.theta_rad),
            u2 * math.sin(o.theta_rad), 0.0)

    def _attitude(self) -> Any:
        o = self.fw.odom
        if o is None:
            return None
        return mav.MAVLink_attitude_message(self._time_ms(), 0.0, 0.0, o.theta_rad, 0.0, 0.0,
                                            self._last_u[0])

    def _origin(self) -> tuple[float, float] | None:
        if self.fw.origin_latlon is not None:
            return self.fw.origin_latlon
        items = self.missions.mission
        if items and items[0].is_global:
            return items[0].x, items[0].y
        return None

    def _global_position(self) -> Any:
        o, origin = self.fw.odom, self._origin()
        if o is None or origin is None:
            return None
        lat, lon = ned_to_latlon(o.x_m, o.y_m, *origin)
        hdg = int(round(math.degrees(o.theta_rad) * 100)) % 36000
        u2 = self._last_u[1]
        return mav.MAVLink_global_position_int_message(
            self._time_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), 0, 0,
            int(u2 * math.cos(o.theta_rad) * 100), int(u2 * math.sin(o.theta_rad) * 100), 0, hdg)

    def _home_position(self) -> Any:
        origin = self._origin()
        if origin is None:
            return None
        return mav.MAVLink_home_position_message(
            int(round(origin[0] * 1e7)), int(round(origin[1] * 1e7)), 0, 0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _gps_origin(self) -> Any:
        origin = self._origin()
        if origin is None:
            return None
        return mav.MAVLink_gps_global_origin_message(
            int(round(origin[0] * 1e7)), int(round(origin[1] * 1e7)), 0)

    def _nav_output(self) -> Any:
        if self.ctl is None or not self.driving_started:
            return None
        st = self.ctl.status
        p = self.route.plan if self.route else None
        tgt = 0.0
        if p is not None and self.fw.odom is not None:
            w = p.waypoints[st.segment - 1]
            tgt = math.degrees(math.atan2(w.y_m - self.fw.odom.y_m, w.x_m - self.fw.odom.x_m))
        bearing = math.degrees(math.remainder(st.theta_a_rad, 2 * math.pi))
        return mav.MAVLink_nav_controller_output_message(
            0.0, 0.0, int(round(bearing)), int(round(tgt)),
            min(int(round(st.e_norm_m)), 65535), 0.0, 0.0, float(st.xtrack_m))

    def _autopilot_version(self) -> Any:
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
        return mav.MAVLink_autopilot_version_message(
            caps, 0x00010000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)

    # ---- the loop ----------------------------------------------------------------------
    def tick(self, loop_s: float, wall_s: float) -> None:
        """One control period: links, protocols, controller, setpoint, due telemetry."""
        self.counters.ticks += 1
        self.read_links(wall_s)
        self.sched.run(loop_s, wall_s)
        self._flush()

    def run(self, stop: Any = None, max_ticks: int | None = None) -> None:
        """Run until stop.is_set() (or max_ticks). Never raises for link trouble."""
        T = 1.0 / self.rate_hz
        if self.cfg.clock == "vehicle":
            self._run_vehicle_clock(stop, max_ticks)
            return
        wall = self.wall
        dl = self.deadlines = Deadlines(T, wall.now())
        self.stats.deadlines = dl
        while not (stop is not None and stop.is_set()) and not (
                max_ticks is not None and self.counters.ticks >= max_ticks):
            target = dl.next()
            while True:  # wait for the deadline, reading what arrives meanwhile
                now = wall.now()
                if now >= target - 0.0003:
                    break
                fds = self._fds()
                if fds and hasattr(wall, "wait_readable"):
                    if wall.wait_readable(fds, target - 0.0003):
                        self.read_links(wall.now())
                else:
                    wall.sleep_until(target - 0.0003)
            wall.sleep_until(target)
            start = wall.now()
            try:
                self.tick(start, start)
            except Exception:
                self.counters.exceptions += 1
                log.exception("tick failed")
            end = wall.now()
            self.stats.record(start - target, end - start)
            dl.after_tick(end)

    def _run_vehicle_clock(self, stop: Any, max_ticks: int | None) -> None:
        """Tick once per new odometry sample, at the firmware's time; GCS work on wall time."""
        wall = self.wall
        last_seq = self.fw.odom_seq
        last_wall_jobs = 0.0
        while not (stop is not None and stop.is_set()) and not (
                max_ticks is not None and self.counters.ticks >= max_ticks):
            fds = self._fds()
            if fds and hasattr(wall, "wait_readable"):
                wall.wait_readable(fds, wall.now() + 0.01)
            else:
                wall.sleep_until(wall.now() + 0.001)
            now = wall.now()
            self.read_links(now)
            if self.fw.odom_seq != last_seq:
                last_seq = self.fw.odom_seq
                t0 = time.perf_counter()
                try:
                    self.counters.ticks += 1
                    self.sched.run(self.fw.odom.t_s, now)  # type: ignore[union-attr]
                    self._flush()
                except Exception:
                    self.counters.exceptions += 1
                    log.exception("tick failed")
                self.stats.record(0.0, time.perf_counter() - t0)
                last_wall_jobs = now
            elif now - last_wall_jobs > 0.02:
                # No odometry: keep the ground-station side alive on wall time.
                last_wall_jobs = now
                self.sched.run(math.nan, now, loop_jobs=False)
                self._flush()

    def _fds(self) -> list[int]:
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


def default_state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "vfo-rt"


__all__ = ["Service", "ServiceConfig", "default_state_dir", "LIMIT_NONE"]
