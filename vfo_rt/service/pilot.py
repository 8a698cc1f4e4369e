"""The mission driving: the active route and its controller, the control job, and the
VehicleControl commands (arm, mode, mission start, current item) that move the driving
state machine (`driving.Driving`). Its actions are carried out here, in `_act`.

Arming puts the firmware in GUIDED and arms it, and is answered with what the autopilot did:
COMMAND_ACK IN_PROGRESS at once, then ACCEPTED when it reports armed + GUIDED, or its own
refusal (FAILED, DENIED ...), or FAILED when it does not confirm within the engage retries
(ENGAGE_TRIES x COMMAND_RETRY_S). An autopilot already armed in GUIDED is answered ACCEPTED
at once. Disarming (by the operator, or because the firmware disarmed, rebooted or dropped its
link) puts it in HOLD and disarms it. A pilot or failsafe taking it out of GUIDED stops the
mission (OVERRIDDEN, HOLD shown); AUTO asks for GUIDED again and resumes.

`Pilot` is the service's base class: it uses the parts `Service` wires (declared below).
Why ~450 lines: the commands, the control job and the table's actions all change the one
route/controller pair; splitting them would pass that pair around by hand.
"""

from __future__ import annotations

import json
import logging
import math
from concurrent.futures import Executor
from typing import IO, Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.vfo import ControllerConfig, VfoController
from vfo_rt.io.clock import Clock
from vfo_rt.io.links import Link
from vfo_rt.mavlink import modes
from vfo_rt.mavlink.commands import CommandServer, Result
from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.mission_plan import (
    Prepared,
    start_segment,
)
from vfo_rt.mavlink.mission_server import MissionRejected, MissionServer
from vfo_rt.mavlink.params import ParamStore, controller_config
from vfo_rt.mavlink.types import Outgoing, statustext
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import Route
from vfo_rt.service.driving import (
    AUTO_PHASES,
    STEPPED_ROW_PHASES,
    Driving,
    Engagement,
    Event,
    Odometry,
    Phase,
    Refused,
)
from vfo_rt.service.fencing import Fencing
from vfo_rt.service.oplog import log_protocol
from vfo_rt.service.planning import MissionPlanning
from vfo_rt.service.streams import Streams

log = logging.getLogger("vfo_rt.service.pilot")

ACCEPTED, DENIED = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
IN_PROGRESS, FAILED = mav.MAV_RESULT_IN_PROGRESS, mav.MAV_RESULT_FAILED
ARM_CMD = mav.MAV_CMD_COMPONENT_ARM_DISARM
SEV_INFO, SEV_WARN, SEV_CRIT = mav.MAV_SEVERITY_INFO, mav.MAV_SEVERITY_WARNING, mav.MAV_SEVERITY_CRITICAL
_MODE_EVENTS = {modes.HOLD: Event.SET_HOLD, modes.GUIDED: Event.SET_GUIDED}
_LOUD = frozenset({Event.STOP, Event.CLEAR})  # "HOLD: why" told to the operator


class Pilot(Fencing, MissionPlanning):
    # wired by the service
    fw: FirmwareSide
    vehicle: Link
    wall: Clock
    params: ParamStore
    missions: MissionServer
    commands: CommandServer
    streams: Streams
    counters: Any
    odom_age: Any  # deque[float]
    _outbox: list[Outgoing]
    _debug: bool  # -v: protocol detail (vfo_rt.protocol)
    _control_log: IO[str] | None

    def __init__(self, answer_always: bool, vehicle_clock: bool = False) -> None:
        self.route: Route | None = None
        self.ctl: VfoController | None = None
        self.drive = Driving()
        self.saved_origin: tuple[float, float] | None = None  # the stored mission's
        self.last_u = (0.0, 0.0)  # the latest command (rad/s, m/s)
        self._answer_always = answer_always  # a setpoint for every sample, also disarmed
        self._vehicle_clock = vehicle_clock  # vehicle timeouts in firmware time
        self._odom_tmo = float(self.params.get("VFO_ODOM_TMO"))
        self._announce: str | None = None  # STATUSTEXT for the first driving tick
        self._mission_dirty = False
        self._stepped_seq = -1
        self._reported_passes = 0
        self._prepared: Prepared | None = None  # the last mission planned, with its prediction
        self._planner: Executor | None = None  # plans uploads under way, predicts reports
        self._report = None
        self._init_fencing()

    # ---- the driving state, read --------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.drive.armed

    @property
    def mode(self) -> int:
        return self.drive.mode

    @property
    def mission_done(self) -> bool:
        return self.drive.mission_done

    @property
    def odom_lost(self) -> bool:
        return self.drive.odom_lost

    @property
    def driving(self) -> bool:
        return self.drive.driving

    # ---- the driving state, moved --------------------------------------------------------
    def _event(self, ev: Event, seg: int = 0, why: str = "") -> None:
        """Apply `ev` and carry out its actions (seg: the way-point segment an item action
        names; why: the reason told with a stop). Raises driving.Refused."""
        for action in self.drive.handle(ev):
            self._act(action, ev, seg, why)

    def _act(self, action: str, ev: Event, seg: int, why: str) -> None:
        ctl = self.ctl
        if action in ("start_current", "start_at", "restart"):
            assert ctl is not None and self.route is not None
            if action == "start_current":
                seg = self.route.segment_of_seq(max(self.missions.current_seq, 1)) or 1
            elif action == "restart":
                seg = 1
            ctl.reset(seg)
            self._reported_passes = 0
            self._set_current(self._wp_seq(seg))
            self._announce = f"AUTO: mission {'restarted' if action == 'restart' else 'started'}"
        elif action == "resume":
            assert ctl is not None
            self._announce = f"AUTO: resuming toward #{self._wp_seq(ctl.status.segment)}"
        elif action == "hold":
            if ev in _LOUD:
                self._outbox += statustext(SEV_INFO, f"HOLD: {why}")
        elif action in ("reset_to", "jump_to"):
            assert ctl is not None
            if action == "jump_to":
                ctl.set_segment(seg)  # from wherever the vehicle is, keeping time
            else:
                ctl.reset(seg)
            self._reported_passes = len(ctl.status.passed)
            self._set_current(self._wp_seq(seg))
        elif action == "complete":
            assert ctl is not None
            if ctl.config.settle_s <= 0.0:  # the paper's final stage: stop; else hold on
                self.last_u = (0.0, 0.0)
            st = ctl.status
            tn = st.passed[-1][2] if st.passed else float("nan")
            self._outbox += statustext(SEV_INFO, f"Mission complete: tau_N {tn:.2f} s")
            self._outbox.append(Outgoing(self.streams.mission_current(), None))
        elif action in ("request_arm", "reengage"):
            self._send_vehicle(self.fw.engage(True, self.wall.now()))
            if action == "reengage":
                self._outbox += statustext(SEV_INFO, "Asking the autopilot for GUIDED again")
        elif action == "engaged":
            self._outbox += self.commands.finish(ARM_CMD, ACCEPTED)
            self._outbox += statustext(SEV_INFO, "Armed")
        elif action == "arm_refused":
            r = self.fw.engage_result
            why = ("Arm: autopilot did not confirm armed in GUIDED" if r is None
                   else f"Arm: autopilot refused ({_result_name(r)})")
            out = self.commands.finish(ARM_CMD, FAILED if r is None else r, why)
            self._outbox += out or statustext(SEV_WARN, why)  # finish() tells the asker
        elif action == "overridden":
            mode = self.fw.fw_mode
            name = modes.name(mode) if mode is not None else "another mode"
            text = f"Autopilot in {name}: stopped" if ev is Event.FW_LEFT_GUIDED else why
            self._outbox += statustext(SEV_WARN, f"{text}, AUTO resumes")
        elif action == "disarm":
            if ev is Event.DISARM:  # the disarm's own ACK answers the station
                self.commands.pending.pop(ARM_CMD, None)
            else:
                self._outbox += self.commands.finish(ARM_CMD, FAILED, f"Arm: {why}")
            # Also when disarmed already: an explicit disarm must reach a firmware a previous
            # run left armed.
            odom = self.fw.odom
            if odom is not None:
                self.vehicle.send(self.fw.setpoint(0.0, 0.0, odom.time_boot_ms))
            self._send_vehicle(self.fw.engage(False, self.wall.now()))
        elif action == "odom_lost":
            odom = self.fw.odom
            assert odom is not None
            self.counters.odom_timeouts += 1
            self.last_u = (0.0, 0.0)
            self.vehicle.send(self.fw.setpoint(0.0, 0.0, odom.time_boot_ms))
            self._outbox += statustext(SEV_CRIT, f"Odometry lost (> {self._odom_tmo:g} s): stopped")
        elif action == "fence_breach":
            self._outbox += statustext(SEV_CRIT, f"Fence breach: {why}")  # zone, place, HOLD
        elif action == "fence_back":
            self._outbox += statustext(SEV_INFO, "Fence: no breach now")
        elif action == "odom_back":
            if ctl is not None:
                ctl.resync()  # the rover may have moved and turned during the gap
            text = "Odometry back: resuming" if self.drive.driving else "Odometry back"
            self._outbox += statustext(SEV_INFO, text)
        else:
            raise ValueError(f"no such action: {action}")

    def _stop(self, ev: Event, why: str) -> None:
        """Leave AUTO (HOLD, or GUIDED for SET_GUIDED); the command drops to zero."""
        self._event(ev, why=why)
        self.last_u = (0.0, 0.0)

    def _drop_arm(self, why: str) -> None:
        """The firmware disarmed, refused to engage or restarted: disarm, if armed."""
        if self.drive.refusal(Event.DROP_ARM) is not None:
            return
        self._outbox += statustext(SEV_WARN, f"Disarmed: {why}")
        self._stop(Event.DROP_ARM, why)

    def _firmware_gone(self, why: str) -> None:
        """The firmware may have rebooted: no controller state survives, nor arming."""
        self._event(Event.FW_RESTARTED)
        self._drop_arm(why)

    def _odom_stale_s(self, odom: Any, wall_s: float) -> float:
        """How old the latest sample is, for the odometry timeout. On the vehicle clock time
        is the firmware's and moves only with its samples, so a host stall (or a simulator
        holding its time) is no age; a firmware link that dropped is a lost firmware."""
        if not self._vehicle_clock:
            return wall_s - odom.wall_s
        return 0.0 if self.vehicle.connected else math.inf

    def _odometry_failsafe(self, wall_s: float) -> None:
        odom = self.fw.odom
        stale = odom is None or self._odom_stale_s(odom, wall_s) > self._odom_tmo
        if stale and odom is not None:
            self._event(Event.ODOM_LOST)
        elif not stale:
            self._event(Event.ODOM_BACK)

    def _origin_changed(self) -> None:
        self._fence_origin_changed()
        if self.route is not None and any(it.is_global for it in self.route.items[1:]):
            if self.drive.under_way:
                self._outbox += statustext(SEV_WARN, "Firmware origin changed: AUTO "
                                           "keeps the old one until HOLD")
            else:
                self._replan("origin change")

    # ---- VehicleControl (used by CommandServer) -----------------------------------------
    def arm(self, force: bool) -> Result:
        if not self.drive.armed and not force:
            if self.fw.odom is None or self.drive.odom_lost:
                return DENIED, "Arm: no odometry from the firmware"
            if not self.vehicle.connected:
                return DENIED, "Arm: firmware link down"
        ready = self.fw.ready  # the autopilot is armed in GUIDED already (e.g. vfo-sim's)
        self._event(Event.ARM)
        if self.drive.engagement is Engagement.ARMING and ready:
            self._event(Event.FW_ENGAGED)
        return (ACCEPTED if self.drive.armed else IN_PROGRESS), ""

    def disarm(self, force: bool) -> Result:
        was = self.drive.armed
        self._stop(Event.DISARM, "disarmed")
        if was:
            self._outbox += statustext(SEV_INFO, "Disarmed")
        return ACCEPTED, ""

    def set_mode(self, custom_mode: int) -> Result:
        if custom_mode == modes.AUTO:
            try:
                self._event(Event.SET_AUTO)
            except Refused as exc:
                return DENIED, str(exc)
            return ACCEPTED, ""  # after an override, OVERRIDDEN -> ARMING asked for GUIDED
        ev = _MODE_EVENTS.get(custom_mode)
        if ev is None:
            return DENIED, (f"Mode {custom_mode} not supported (HOLD {modes.HOLD}, "
                            f"AUTO {modes.AUTO}, GUIDED {modes.GUIDED})")
        self._stop(ev, modes.name(custom_mode))
        return ACCEPTED, ""

    def mission_start(self, first_seq: int) -> Result:
        """MAV_CMD_MISSION_START: start at `first_seq` (0: the first way-point). A mission
        already running in AUTO is left alone unless another item is named, as ArduPilot does:
        MAVSDK sends AUTO and then MISSION_START, which must not start it a second time."""
        refused = self.drive.refusal(Event.MISSION_START)
        if refused is not None:
            return DENIED, refused
        assert self.route is not None
        if self.drive.auto and first_seq in (0, self.missions.current_seq):
            return ACCEPTED, ""
        seg = self.route.segment_of_seq(max(first_seq, 1))
        if seg is None:
            return DENIED, f"Mission start: no way-point at or after item {first_seq}"
        self._event(Event.MISSION_START, seg)
        return ACCEPTED, ""

    def set_mission_current(self, seq: int) -> Result:
        refused = self.drive.refusal(Event.SET_CURRENT)
        if refused is not None:
            return DENIED, refused
        assert self.route is not None
        seg = self.route.segment_of_seq(max(seq, 1))
        if seg is None or seq >= len(self.missions.mission):
            return DENIED, f"Set current: no item {seq}"
        self._event(Event.SET_CURRENT, seg)
        return ACCEPTED, ""

    # ---- the control job -----------------------------------------------------------------
    def job_control(self, loop_s: float, wall_s: float) -> None:
        """The hot path (every tick, up to 500 Hz): one controller step per new sample.
        Driving's states are read as attributes here, not through its properties (armed,
        driving, odom_lost, mission_done): a call each is most of the job's own cost."""
        fw = self.fw
        odom = fw.odom
        if odom is None:
            return
        age = wall_s - odom.wall_s
        ctl = self.ctl
        d = self.drive
        armed = d.engagement is Engagement.ARMED
        phase = d.phase
        # After "Mission complete" (VFO_SETTLE_T > 0) the final stage goes on holding the pose
        # closed-loop while armed, instead of an open-loop zero the lagging wheels coast through.
        if (ctl is not None and armed and d.odometry is not Odometry.LOST
                and (phase in AUTO_PHASES or (phase is Phase.DONE and ctl.config.settle_s > 0.0))
                and (age if not self._vehicle_clock else self._odom_stale_s(odom, wall_s))
                <= self._odom_tmo):
            seq = fw.odom_seq
            if seq != self._stepped_seq:
                self._stepped_seq = seq
                if self._announce is not None:
                    self._outbox += statustext(SEV_INFO, self._announce)
                    self._announce = None
                if phase in STEPPED_ROW_PHASES:  # elsewhere it changes nothing (driving.py)
                    d.handle(Event.STEPPED)
                u1, u2 = ctl.step(odom.t_s, odom.theta_rad, odom.x_m, odom.y_m)
                st = ctl.status
                if len(st.passed) != self._reported_passes or st.complete:
                    holds = ctl.config.settle_s > 0.0  # as it was before the events below
                    self._report_progress()
                    if d.mission_done and not holds:
                        u1 = u2 = 0.0
                self.last_u = (u1, u2)
                if self._control_log is not None:
                    self._log_tick(odom)
            else:
                u1, u2 = self.last_u  # no new sample: hold the command
        else:
            u1 = u2 = 0.0
            self.last_u = (0.0, 0.0)
        eng = d.engagement  # again: the events above may have moved it
        if eng is Engagement.ARMED or eng is Engagement.ARMING or self._answer_always:
            self.vehicle.send(fw.setpoint(u1, u2, odom.time_boot_ms))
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
        if st.complete and not self.drive.mission_done:
            self._event(Event.COMPLETED)

    def _log_tick(self, odom: Any) -> None:
        st = self.ctl.status  # type: ignore[union-attr]
        self._control_log.write(json.dumps({  # type: ignore[union-attr]
            "t": odom.t_s, "theta": odom.theta_rad, "x": odom.x_m, "y": odom.y_m,
            "segment": st.segment, "theta_a": st.theta_a_rad, "e_norm": st.e_norm_m,
            "u1": st.u1_radps, "u2": st.u2_mps, "limit": st.limit, "complete": st.complete,
        }) + "\n")

    # ---- the mission ---------------------------------------------------------------------
    def _controller_config(self) -> ControllerConfig:
        return controller_config(self.params.snapshot())

    def _replace_mission(self, items: list[MissionItem], route: Route) -> int | None:
        """A complete, accepted upload: swap atomically. Under way, driving continues toward
        the current item of the new mission (the first way-point at or after the current seq,
        else its last way-point); otherwise the new mission starts from its first way-point."""
        seg = 1
        keep = self.drive.under_way
        if route.plan is not None and keep:
            seg = start_segment(route, self.missions.current_seq)
        self._install_route(route, seg, keep=keep)
        self._mission_dirty = True
        self._say_report(route)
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
            self._event(Event.NEW_MISSION)
        self.route = route
        self._reported_passes = len(self.ctl.status.passed)

    def _clear_mission(self) -> None:
        self._stop(Event.CLEAR, "mission cleared")
        self.route = None
        self.ctl = None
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
        keep = self.drive.under_way
        seg = self.ctl.status.segment if keep and self.ctl else (
            route.segment_of_seq(max(self.missions.current_seq, 1)) or 1)
        self._install_route(route, seg, keep=keep)
        self._outbox += statustext(SEV_INFO, f"Re-planned after {why}")
        self._say_report(route, skip=1)

    def _on_set_current_msg(self, seq: int) -> bool:
        return self.set_mission_current(seq)[0] == ACCEPTED

    def _set_current(self, seq: int) -> None:
        """Record way-point `seq` as current and tell the ground stations."""
        self.missions.set_current(seq)
        self._outbox.append(Outgoing(self.streams.mission_current(), None))

    def _wp_seq(self, segment: int) -> int:
        assert self.route is not None and self.route.plan is not None
        return self.route.plan.waypoints[segment - 1].seq

    def _send_vehicle(self, msgs: list[Any]) -> None:
        """Commands and stream requests to the firmware (setpoints go straight out)."""
        for m in msgs:
            if self._debug:
                log_protocol("to", f"firmware ({self.vehicle.url})", m)
            self.vehicle.send(m)


def _result_name(result: int) -> str:
    entry = mav.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"result {result}"
