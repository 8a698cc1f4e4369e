"""`vfo-rt run`: the fixed-rate VFO control service between a firmware and ground stations.

Toward ground stations it is the rover (sys 1, comp 1, ArduPilot autopilot type, Rover mode
numbers); toward the firmware it is an onboard computer (comp 191) sending velocity setpoints.
The protocol cores (mission, parameters, commands, firmware side) are sans-IO; this module
wires them to the links, the clock and the scheduler table, next to the ground-station router
(`router`), the telemetry streams (`streams`), the state directory (`persistence`), the loop
(`loop`) and the mission driving (`pilot`, whose state machine is `driving`).
"""

from __future__ import annotations

import logging
import os
import select
import time
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import Clock, WallClock
from vfo_rt.io.links import Link, fd_changes
from vfo_rt.mavlink import firmware_side as fwe
from vfo_rt.mavlink import modes
from vfo_rt.mavlink.commands import CommandServer, Result
from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.mission_server import MissionServer
from vfo_rt.mavlink.param_merge import ParamMerge
from vfo_rt.mavlink.param_server import ParamServer
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mavlink.types import Outgoing, Peer, statustext
from vfo_rt.service.driving import Event
from vfo_rt.service.loop import Loop
from vfo_rt.service.oplog import log_protocol, log_statustexts, log_transition, state_log
from vfo_rt.service.persistence import Persistence
from vfo_rt.service.pilot import Pilot
from vfo_rt.service.router import COMMANDS, COMPANION_COMPID, MISSIONS, PARAMS, Forwarder, Router
from vfo_rt.service.scheduler import Scheduler, schedule
from vfo_rt.service.streams import Streams

log = logging.getLogger("vfo_rt.service.service")

SEV_INFO, SEV_WARN = mav.MAV_SEVERITY_INFO, mav.MAV_SEVERITY_WARNING
STAMP_MAX_AGE_S = 1.0  # a kernel stamp older than this, or after the read, is not believed
# Back after a drop, a disarmed heartbeat ahead of the first sample waits this long at most for
# that sample: a rebooted firmware is disarmed too, and only its clock (gone back) says which
DISARM_VERDICT_S = 1.0
ROUTE_PARAMS = frozenset({"VFO_KP", "VFO_ETA", "WP_SPEED", "WP_RADIUS",  # change -> re-plan
                          "VFO_CORRIDOR", "VFO_AUTO_ETA"})
CONTROLLER_PARAMS = frozenset({"VFO_K1", "VFO_PROFILE", "VFO_ACCEL_DEC", "VFO_YAW_TOL",
                               "VFO_WMAX", "VFO_VMAX", "VFO_TRACK_W", "VFO_WHEEL_MAX",
                               "VFO_LAG_TAU", "VFO_SETTLE_T", "VFO_SETTLE_V", "VFO_SETTLE_W",
                               "VFO_REVERSE"})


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
    short_slice: bool = True  # wall clock: the loop's thread on a short slice (sched_slice)
    # Under way an upload is planned beside the loop: "thread" (a worker thread), or "inline"
    # (at once, but answered from the next poll as the thread's would be: sans-IO tests).
    planning: str = "thread"


@dataclass
class Counters:
    ticks: int = 0
    setpoints: int = 0
    odom_timeouts: int = 0
    gcs_msgs: int = 0
    gcs_refused: int = 0
    bad_frames: int = 0
    exceptions: int = 0


class Service(Pilot):
    """The service's parts, wired; run() drives it, tests may call tick() directly.
    The mission, the controller and the VehicleControl commands are `Pilot`'s."""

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
        self._fd_key = -1  # fd_changes() when _fds / _stamped_fd were worked out
        self._fds: list[int] = []
        self._stamped_fd: int | None = None
        # the vehicle-clock loop wakes on each sample and reads it at once: no stamps needed
        vehicle.set_arrival_stamps(config.clock != "vehicle")
        self.gcs = list(gcs)
        self.wall = wall or WallClock()
        self.clock = clock or self.wall
        self.counters = Counters()
        self._debug = logging.getLogger("vfo_rt.protocol").isEnabledFor(logging.DEBUG)  # -v
        self.params = ParamStore()
        self.persist = Persistence(config.state_dir)
        self.persist.load_params(self.params)
        self.rate_hz = float(config.rate_hz or self.params.get("VFO_RATE_HZ"))
        self.sysid = config.sysid
        self.fw = FirmwareSide(self.sysid, config.fw_sysid, config.fw_compid)
        self.missions = MissionServer(
            self.sysid, config.compid, self._validate_upload, self._replace_mission,
            on_clear=self._clear_mission, on_set_current=self._on_set_current_msg)
        self.param_server = ParamServer(self.params, self.sysid, config.compid)
        self.param_merge = ParamMerge(self.param_server, config.fw_sysid, config.fw_compid)
        self.param_merge.start(self.wall.now())  # no firmware ever: the VFO list alone
        self.commands = CommandServer(self.sysid, config.compid, self)
        self._outbox: list[Outgoing] = []  # to ground stations, sent by flush()
        self.forwarder = Forwarder(self.sysid, config.compid, vehicle, config.fw_sysid,
                                   config.fw_compid, lambda: self.drive.driving,
                                   self.param_merge.handle_firmware)
        self.router = Router(self.sysid, config.compid, self.gcs, config.gcs_allow,
                             {MISSIONS: self._handle_mission, PARAMS: self._handle_params,
                              COMMANDS: self.commands.handle}, self.counters, self._outbox,
                             self.forwarder)
        vehicle_clock = config.clock == "vehicle"  # lockstep: every answer, firmware time
        Pilot.__init__(self, answer_always=vehicle_clock, vehicle_clock=vehicle_clock)
        if config.planning not in ("thread", "inline"):
            raise ValueError(f"planning must be 'thread' or 'inline', got {config.planning!r}")
        self._planning_mode = config.planning
        self._veh_connected = False
        self._veh_ever_connected = False
        self._seq_at_link_back: int | None = None  # fw.odom_seq when the link last came back
        self._held_disarm_s: float | None = None  # a disarm not yet told (see DISARM_VERDICT_S)
        self._fw_state: tuple[bool, int | None] | None = None  # (armed, mode) last logged
        self.router.debug = self._debug
        self.drive.on_change = log_transition
        self.loop = Loop(self, config.phase_lock, config.short_slice)
        self.stats = self.loop.stats  # the loop's timing figures
        self.streams = Streams(self, self.gcs, self.wall, self.stats)
        self.odom_age: deque[float] = deque(maxlen=65536)  # sample arrival -> setpoint, s
        self._cpu_mark = (time.monotonic(), time.process_time())
        self.cpu_share = 0.0
        self.sched = Scheduler.of(schedule(self))
        self._control_log = open(config.control_log, "a") if config.control_log else None  # noqa: SIM115
        self.params.add_listener(self._on_param)
        self._restore_fence_file()  # first: the mission restored next must fit in it
        self._restore_mission()
        self.vehicle.on_connect = self._on_vehicle_connect

    # ---- persistence -------------------------------------------------------------------
    def _restore_mission(self) -> None:
        restored = self.persist.load_mission(self._validate_mission, self._set_saved_origin)
        if restored is None:
            return
        items, current, route = restored
        self.missions.restore(items, current)
        if route.plan is not None:
            self._install_route(route, route.segment_of_seq(max(self.missions.current_seq, 1)) or 1)
            log.info("restored mission: %d way-points (mode HOLD, disarmed)", route.n_waypoints)
            self._say_report(route, say=False)  # predicted beside the loop, for later checks

    def _restore_fence_file(self) -> None:
        restored = self.persist.load_fence()
        if restored is None:
            return
        items, origin = restored
        if self._restore_fence(items, origin):
            log.info("restored fence: %d zones", len(self.fence.zones))
        else:
            log.warning("stored fence not restored: it no longer builds")

    def _set_saved_origin(self, origin: tuple[float, float] | None) -> None:
        self.saved_origin = origin

    def _save_mission(self) -> None:
        self.persist.save_mission(self.missions.mission, self.missions.current_seq,
                                  self.fw.origin_latlon or self.saved_origin)

    def _handle_mission(self, m: Any, wall_s: float) -> list[Outgoing]:
        return self._missions_changed(self.missions.handle(m, wall_s))

    def _missions_changed(self, out: list[Outgoing]) -> list[Outgoing]:
        """After the mission server handled a message or a poll (an upload planned beside the
        loop is answered from poll): save what changed, tell the current item."""
        if self._mission_dirty:
            self._mission_dirty = False
            self._save_mission()
            out.append(Outgoing(self.streams.mission_current(), None))
        if self._fence_dirty:
            self._fence_dirty = False
            self.persist.save_fence(self.missions.plan(mav.MAV_MISSION_TYPE_FENCE),
                                    self.fence_origin)
        return out

    def _handle_params(self, m: Any, wall_s: float) -> list[Outgoing]:
        routed = self.param_merge.handle_station(m, wall_s)
        self._send_vehicle(routed.to_firmware)
        return routed.to_stations

    # ---- VehicleControl: the streams' part ----------------------------------------------
    def request_message(self, msg_id: int, dest: Peer) -> tuple[int, list[Outgoing]]:
        return self.streams.request_message(msg_id, dest)

    def set_message_interval(self, msg_id: int, interval_us: float) -> Result:
        return self.streams.set_message_interval(msg_id, interval_us)

    # ---- scheduled jobs (job_control is Pilot's) ----------------------------------------
    def job_telemetry(self, loop_s: float, wall_s: float) -> None:
        self.streams.job_telemetry(loop_s, wall_s)

    def job_protocols(self, loop_s: float, wall_s: float) -> None:
        self._outbox += self._missions_changed(self.missions.poll(wall_s))
        self.poll_report()
        self._outbox += self.param_server.poll(wall_s)
        routed = self.param_merge.poll(wall_s)
        self._outbox += routed.to_stations
        self._send_vehicle(routed.to_firmware)

    def job_failsafes(self, loop_s: float, wall_s: float) -> None:
        self._odometry_failsafe(wall_s)
        if (int(self.params.get("FS_GCS_ENABLE")) == 1
                and self.router.check_gcs_lost(wall_s, float(self.params.get("FS_GCS_TIMEOUT")))
                and self.drive.auto):
            self._stop(Event.STOP, "ground station lost")

    def job_vehicle_upkeep(self, loop_s: float, wall_s: float) -> None:
        self.vehicle.send(self.fw.companion_heartbeat())
        self._send_vehicle(self.fw.upkeep(wall_s))
        if self.fw.events:
            self._on_fw_events()
        if self._held_disarm_s is not None:  # no read brings the verdict: time does
            self._tell_held_disarm(wall_s)
        self._watch_firmware(wall_s)
        connected = self.vehicle.connected
        if self._veh_connected and not connected:
            # The odometry failsafe has stopped the controller; the firmware's guided timeout
            # stops the rover. Stay armed so the mission resumes when the link returns.
            self._outbox += statustext(SEV_WARN, "Firmware link lost: waiting for it")
        self._veh_connected = connected
        if connected and (self.fw.odom is None or self.drive.odom_lost):
            # No odometry: (re)ask for the streams, e.g. after the firmware restarted.
            self._send_vehicle(self.fw.stream_requests(self.rate_hz, wall_s))

    def _watch_firmware(self, wall_s: float) -> None:
        """Log the firmware's own arming and mode when they change; say when another
        controller commands it (once per episode, see mavlink.other_controllers)."""
        fw = self.fw
        state = (fw.fw_armed, fw.fw_mode)
        if fw.fw_mode is not None and state != self._fw_state:
            self._fw_state = state
            state_log.info("firmware: %s, %s", "armed" if fw.fw_armed else "disarmed",
                           modes.name(fw.fw_mode))
        others = fw.others
        others.expire(wall_s)
        if others.reports:
            for warn, text in others.reports:
                self._outbox += statustext(SEV_WARN if warn else SEV_INFO, text)
            others.reports.clear()

    def job_loop_report(self, loop_s: float, wall_s: float) -> None:
        t, c = time.monotonic(), time.process_time()
        t0, c0 = self._cpu_mark
        self._cpu_mark = (t, c)
        if t > t0:
            self.cpu_share = (c - c0) / (t - t0)
        if self.fw.odom is None:
            # No figures worth printing yet: the loop idles (or spins) without samples.
            state = "link up, no odometry yet" if self.vehicle.connected else "link down"
            log.info("waiting for the firmware at %s (%s)", self.vehicle.url, state)
        elif self.stats.count > 0:  # not the first call, at the loop's start
            log.info("%s, cpu %.1f%%", self.stats.line(), 100 * self.cpu_share)

    # ---- parameters --------------------------------------------------------------------
    def _on_param(self, name: str, value: Any) -> None:
        self.persist.save_params(self.params)
        try:
            if name == "VFO_ODOM_TMO":
                self._odom_tmo = max(float(value), self.fw.min_odometry_timeout_s() or 0.0)
            elif name == "FENCE_ENABLE":
                self._fence_recheck("Fence on")
            elif name in ROUTE_PARAMS:
                self._replan(f"{name} change")
            elif name in CONTROLLER_PARAMS and self.ctl is not None:
                self.ctl.set_config(self._controller_config())
                if self.params.get("VFO_CORRIDOR") > 0 or self.params.get("VFO_AUTO_ETA"):
                    self._replan(f"{name} change")  # shaped with the old limits and lag
                else:  # (a re-plan checks the fence itself)
                    self._fence_recheck(f"{name} set")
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
            self._seq_at_link_back = self.fw.odom_seq
        self._veh_ever_connected = self._veh_connected = True
        log.debug("firmware link up: requesting streams at %g Hz", self.rate_hz)
        self._send_vehicle(self.fw.stream_requests(self.rate_hz, self.wall.now()))
        self._send_vehicle(self.param_merge.start(self.wall.now()))

    def _streams_settled(self) -> None:
        """The received pose rate is known: the odometry timeout covers three sample periods
        (VFO_ODOM_TMO is a floor), and the operator reads the rate from the service itself."""
        texts, self.fw.stream_texts = self.fw.stream_texts, []
        for text in texts:
            self._outbox += statustext(SEV_INFO, text)
        floor = self.fw.min_odometry_timeout_s()
        tmo = max(float(self.params.get("VFO_ODOM_TMO")), floor or 0.0)
        if tmo != self._odom_tmo:
            self._odom_tmo = tmo
            log.info("odometry timeout %.3f s (pose rate %s)", tmo, self.fw.rates)

    def _on_fw_events(self) -> None:
        events, self.fw.events = self.fw.events, []
        if fwe.EV_RESTARTED in events:  # a reboot explains what came with it (it disarmed)
            events.sort(key=lambda ev: ev != fwe.EV_RESTARTED)
        for ev in events:
            if ev == fwe.EV_RESTARTED:
                self._outbox += statustext(SEV_WARN, "Firmware restarted")
                self._firmware_gone("firmware restarted")
                self._send_vehicle(self.param_merge.firmware_restarted(self.wall.now()))
            elif ev == fwe.EV_DISARMED:
                if self._no_sample_since_link_back():
                    if self._held_disarm_s is None:  # told once the first sample says why
                        self._held_disarm_s = self.wall.now()
                else:
                    self._drop_arm("firmware disarmed")
            elif ev == fwe.EV_ENGAGED:
                self._event(Event.FW_ENGAGED)
            elif ev == fwe.EV_ENGAGE_FAILED:
                self._stop(Event.FW_REFUSED, "autopilot refused GUIDED/arming")
            elif ev == fwe.EV_LEFT_GUIDED:
                self._stop(Event.FW_LEFT_GUIDED, "autopilot left GUIDED")
            elif ev == fwe.EV_ORIGIN:
                self._origin_changed()
            elif ev == fwe.EV_ODOMETRY:
                self._send_vehicle(self.fw.slow_pose_streams())
            elif ev == fwe.EV_STREAMS:
                self._streams_settled()
            elif ev == fwe.EV_HEARD:
                self._send_vehicle(self.param_merge.firmware_heard(self.wall.now()))

    def _no_sample_since_link_back(self) -> bool:
        return self._seq_at_link_back is not None and self.fw.odom_seq == self._seq_at_link_back

    def _tell_held_disarm(self, wall_s: float) -> None:
        """The disarm held back after a reconnect, once a sample came (a reboot's, with its
        clock gone back, has disarmed already and told it so: nothing more) or time ran out."""
        assert self._held_disarm_s is not None
        if self._no_sample_since_link_back() and wall_s - self._held_disarm_s < DISARM_VERDICT_S:
            return
        self._held_disarm_s = None
        self._drop_arm("firmware disarmed")

    def flush(self) -> None:
        if not self._outbox:
            return
        out = self._outbox[:]  # the router and the streams hold this list: empty it in place
        self._outbox.clear()
        log_statustexts(out)  # the one place STATUSTEXTs leave: the log hears each of them
        for o in out:
            if self._debug:
                log_protocol("to", f"{o.dest[0]}/{o.dest[1]}" if o.dest else "every ground station", o.msg)
            self.router.send(o)

    def read_links(self, wall_s: float, ready: Collection[int] | None = None) -> bool:
        """Drain every link (bounded) and dispatch. True when a new odometry sample came.
        ready: the fds a select() just found readable (None: unknown, read every link)."""
        new_odom = False
        fw = self.fw
        debug = self._debug
        vfd = self.vehicle.fileno() if ready is not None else None
        msgs = self.vehicle.poll(wall_s, readable=vfd is None or ready is None or vfd in ready)
        fw_s = wall_s  # when the firmware's data came: the kernel's stamp, where it gives one
        st = self.vehicle.rx_stamp_s if msgs else None
        if st is not None and wall_s - STAMP_MAX_AGE_S < st <= wall_s:
            fw_s = st
        for m in msgs:
            if fw.handle(m, fw_s):
                new_odom = True
            if debug:
                log_protocol("from", f"firmware {m.get_srcSystem()}/{m.get_srcComponent()}", m)
            self.forwarder.from_firmware(m, wall_s)  # queued; sent after the control job
        if fw.events:
            self._on_fw_events()
        if self._held_disarm_s is not None:
            self._tell_held_disarm(wall_s)
        if fw.statustexts:  # the autopilot's words at its severity ("Arm: ..." is CRITICAL)
            for sev, text in fw.statustexts:
                self._outbox += statustext(sev, f"fw: {text}"[:50])
            fw.statustexts.clear()
        for link in self.gcs:
            fd = link.fileno() if ready is not None else None
            readable = fd is None or ready is None or fd in ready
            for m in link.poll(wall_s, readable=readable):
                self.router.handle(m, link, wall_s)
        self.flush()
        return new_odom

    # ---- the loop ----------------------------------------------------------------------
    def step(self, loop_s: float, wall_s: float, loop_jobs: bool = True,
             read: bool = False, waited: bool = False) -> None:
        """One control period: the due jobs (loop_jobs=False: only the wall-clock ones, the
        firmware's clock has not moved), then what they queued. read=True reads the links
        first (the wall-clock loop; the vehicle-clock loop has just read them); waited: see
        tick()."""
        if loop_jobs:
            self.counters.ticks += 1
        if read:
            stamped = self.stamped_fd() if waited else None
            # a caller that waited on the other links leaves only the stamped one to read
            self.read_links(wall_s, (stamped,) if stamped is not None else self._readable_now())
        self.sched.run(loop_s, wall_s, loop_jobs)
        self.flush()
        self.forwarder.flush(self.router)

    def tick(self, loop_s: float, wall_s: float, waited: bool = False) -> None:
        """One control period: links, protocols, controller, setpoint, due telemetry.
        waited=True: the caller (the wall-clock loop) has read every link but the stamped one
        (stamped_fd) as its data came, up to a moment ago, so the tick reads that one alone
        (no select() to find out; what came for the others meanwhile is read after the
        tick)."""
        self.step(loop_s, wall_s, read=True, waited=waited)

    def run(self, stop: Any = None, max_ticks: int | None = None) -> None:
        """Run until stop.is_set() (or max_ticks). Never raises for link trouble."""
        self.loop.run(self.cfg.clock == "vehicle", stop, max_ticks)

    def _readable_now(self) -> list[int] | None:
        """The links' fds readable right now (one select(0) instead of an empty read per link);
        None (read every link) when there is no fd or select() cannot take them."""
        fds = self.fds()
        if not fds:
            return None
        try:
            return select.select(fds, (), (), 0.0)[0]
        except (OSError, ValueError):
            return None

    def fds(self) -> list[int]:
        """File descriptors of every link, for select() (kept while no link's fd changed: the
        loop asks every tick). The caller must not change the list."""
        if self._fd_key != fd_changes():
            self._refresh_fds()
        return self._fds

    def stamped_fd(self) -> int | None:
        """The firmware link's fd when its reads carry the kernel's arrival times (TCP on
        Linux): the wall-clock loop then need not wake up for its data, the tick reads it."""
        if self._fd_key != fd_changes():
            self._refresh_fds()
        return self._stamped_fd

    def _refresh_fds(self) -> None:
        self._fd_key = fd_changes()
        fds = []
        for link in (self.vehicle, *self.gcs):
            fd = link.fileno()
            if fd is not None:
                fds.append(fd)
        self._fds = fds
        v = self.vehicle
        self._stamped_fd = v.fileno() if v.arrival_stamps else None

    def close(self) -> None:
        if self._planner is not None:  # an upload still being planned is dropped, unanswered
            self._planner.shutdown(wait=False, cancel_futures=True)
        for link in (self.vehicle, *self.gcs):
            link.close()
        if self._control_log is not None:
            self._control_log.close()
        self.persist.close()


def default_state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "vfo-rt"


__all__ = ["COMPANION_COMPID", "Counters", "Service", "ServiceConfig", "default_state_dir"]
