"""The service's geofence: stored like the mission (MAV_MISSION_TYPE_FENCE through the mission
server), persisted, checked against predicted paths, and watched while driving.

What is refused (with FENCE_ENABLE 1; 0 keeps the fence stored but checks nothing):
- a mission whose predicted path leaves the fence ("Mission rejected: predicted path leaves
  inclusion polygon 1 at (3.20, 1.05) m, 0.18 m outside"), the mission before staying active;
- a fence upload that the active mission's predicted path breaks ("Fence rejected: the
  mission's predicted path leaves ..."): the fence before stays. Refusing keeps the rule
  simple: what is stored always fits together, and nothing is lost either way; the operator
  clears or changes the mission first.
A breach of the measured pose (the fence job, 10 Hz on the loop clock) stops AUTO (HOLD) and
says so at CRITICAL; while the pose is in breach AUTO and MISSION_START are refused
(COMMAND_ACK DENIED, "AUTO: fence breached"). Getting back: upload a fence the rover is
inside, clear the fence, or set FENCE_ENABLE 0.

`Fencing` is a base of `Pilot` and uses the parts the service wires (declared below).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.vfo import ControllerConfig
from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.mission_plan import Prepared
from vfo_rt.mavlink.mission_server import MissionRejected, MissionServer
from vfo_rt.mavlink.param_merge import ParamMerge
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mavlink.types import Outgoing, statustext
from vfo_rt.mission.fence import MAX_ITEMS, Fence, FenceError, build_fence
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import Route
from vfo_rt.service.driving import Driving, Event

FENCE_TYPE = mav.MAV_MISSION_TYPE_FENCE
SEV_INFO, SEV_WARN = mav.MAV_SEVERITY_INFO, mav.MAV_SEVERITY_WARNING


def predicted_path_xy(prep: Prepared | None) -> tuple[np.ndarray, np.ndarray]:
    """Where the rover is predicted to drive (x north, y east, m): the prediction's path,
    kept at up to MAX_PATH_POINTS points (a chord of a few control periods: the curve between
    two of them bulges less than about 1 cm at the turn rates the limits allow)."""
    if prep is None or prep.prediction is None:
        return np.empty(0), np.empty(0)
    pr = prep.prediction
    return np.asarray(pr.path_x_m), np.asarray(pr.path_y_m)


class Fencing:
    # wired by the service (and Pilot)
    fw: FirmwareSide
    params: ParamStore
    missions: MissionServer
    drive: Driving
    route: Route | None
    rate_hz: float
    saved_origin: tuple[float, float] | None
    _outbox: list[Outgoing]
    param_merge: ParamMerge
    # Pilot's methods
    _controller_config: Callable[[], ControllerConfig]
    _stop: Callable[[Event, str], None]
    _event: Callable[..., None]
    _active_prepared: Callable[..., Prepared | None]

    def _init_fencing(self) -> None:
        self.fence = Fence()
        self.fence_origin: tuple[float, float] | None = None  # the one the fence was built with
        self.fence_breach: str | None = None  # the zone the measured pose breaks now
        self.fence_breaches = 0  # FENCE_STATUS.breach_count
        self.fence_breach_ms = 0  # FENCE_STATUS.breach_time (firmware time)
        self._fence_dirty = False  # to be saved
        self.missions.register_plan(FENCE_TYPE, "Fence", self._validate_fence,
                                    self._replace_fence, self._clear_fence, MAX_ITEMS)

    # ---- what the rest reads ------------------------------------------------------------
    @property
    def fence_enabled(self) -> bool:
        return int(self.params.get("FENCE_ENABLE")) == 1

    def _fence_origin(self) -> tuple[float, float] | None:
        """The firmware's origin; before it tells one, the stored one or a global home row."""
        origin = self.fw.origin_latlon or self.saved_origin
        if origin is None and self.route is not None and self.route.items:
            home = self.route.items[0]
            if home.is_global and (home.x or home.y):
                origin = (home.x, home.y)
        return origin

    def _fence_guards(self) -> bool:
        """Would the fence check a mission's predicted path now (enabled, with zones)?"""
        return self.fence_enabled and not self.fence.empty

    def _path_breach(self, prep: Prepared | None, fence: Fence) -> Any:
        if fence.empty or prep is None or not self.fence_enabled:
            return None
        xs, ys = predicted_path_xy(prep)
        return fence.path_breach(xs, ys)

    # ---- MAV_CMD_DO_FENCE_ENABLE (VehicleControl) -------------------------------------------
    def fence_enable(self, enable: bool) -> tuple[int, str]:
        """FENCE_ENABLE set as a station's PARAM_SET would set it (the stations are told the
        new value, turning it on checks the mission's path); turning on a fence that is not
        there fails, as on ArduPilot."""
        if enable and self.fence.empty:
            return mav.MAV_RESULT_FAILED, "Fence enable: no fence stored"
        ok, why = self.params.set("FENCE_ENABLE", 1 if enable else 0)
        if not ok:
            return mav.MAV_RESULT_DENIED, f"Fence enable: {why}"
        self._outbox.append(self.param_merge.announce("FENCE_ENABLE"))
        return mav.MAV_RESULT_ACCEPTED, ""

    # ---- the checks -----------------------------------------------------------------------
    def _fence_check(self, prep: Prepared) -> None:
        """Refuse (MissionRejected) a planned mission whose predicted path leaves the fence."""
        breach = self._path_breach(prep, self.fence)
        if breach is not None:
            raise MissionRejected(mav.MAV_MISSION_INVALID, breach.describe("predicted path"))

    def _build_fence(self, items: list[MissionItem]) -> Fence:
        try:
            return build_fence(items, self._fence_origin())
        except FenceError as exc:
            raise MissionRejected(exc.result, exc.message, exc.seq) from exc

    def _validate_fence(self, items: list[MissionItem]) -> Fence:
        fence = self._build_fence(items)
        if self.route is not None:
            breach = self._path_breach(self._active_prepared(), fence)
            if breach is not None:
                raise MissionRejected(mav.MAV_MISSION_INVALID,
                                      breach.describe("the mission's predicted path"))
        return fence

    def _replace_fence(self, items: list[MissionItem], fence: object) -> None:
        assert isinstance(fence, Fence)
        self.fence = fence
        self.fence_origin = self._fence_origin()
        self._fence_dirty = True
        kinds = [z.name.rsplit(" ", 1)[0] for z in fence.zones]
        parts = [f"{kinds.count(k)} {k}{'s' if kinds.count(k) > 1 else ''}"
                 for k in dict.fromkeys(kinds)]
        self._outbox += statustext(SEV_INFO, "Fence: " + (", ".join(parts) or "no zones"))

    def _clear_fence(self) -> None:
        if not self.fence.empty:
            self._outbox += statustext(SEV_INFO, "Fence cleared")
        self.fence = Fence()
        self._fence_dirty = True

    def _restore_fence(self, items: list[MissionItem], origin: tuple[float, float] | None) -> bool:
        """Install the persisted fence (built about its stored origin); False if it no
        longer builds."""
        try:
            self.fence = build_fence(items, origin or self._fence_origin())
        except FenceError:
            return False
        self.fence_origin = origin
        self.missions.restore(items, mtype=FENCE_TYPE)
        return True

    def _fence_origin_changed(self) -> None:
        """The firmware told another origin: global zones move in local metres."""
        origin = self._fence_origin()
        if self.fence.empty or origin == self.fence_origin:
            return
        items = self.missions.plan(FENCE_TYPE)
        try:
            self.fence = build_fence(items, origin)
            self.fence_origin = origin
        except FenceError as exc:
            self._outbox += statustext(SEV_WARN, f"Fence not rebuilt: {exc}")

    def _fence_recheck(self, why: str) -> None:
        """After a change the upload check did not see (the fence turned on, controller
        parameters): say if the mission's predicted path now leaves the fence. It is not
        undone; the fence job stops the rover where a breach happens."""
        if self.fence_enabled and not self.fence.empty and self.route is not None:
            breach = self._path_breach(self._active_prepared(fresh=True), self.fence)
            if breach is not None:
                self._outbox += statustext(
                    SEV_WARN, f"{why}, but the mission's {breach.describe('predicted path')}")

    # ---- the job --------------------------------------------------------------------------
    def job_fence(self, loop_s: float, wall_s: float) -> None:
        """Watch the measured pose (10 Hz): a breach stops AUTO (HOLD), once per breach."""
        odom = self.fw.odom
        zone = None
        if odom is not None and self.fence_enabled and not self.fence.empty:
            zone = self.fence.point_breach(odom.x_m, odom.y_m)
        if zone is not None and self.fence_breach is None:
            self.fence_breaches += 1
            self.fence_breach_ms = int(odom.time_boot_ms) & 0xFFFFFFFF
            where = f"{zone} at ({odom.x_m:.2f}, {odom.y_m:.2f}) m"
            self.fence_breach = zone
            self._stop(Event.FENCE_BREACH, where + (": HOLD" if self.drive.auto else ""))
        elif zone is None and self.fence_breach is not None:
            self.fence_breach = None
            self._event(Event.FENCE_BACK)
        elif zone is not None:
            self.fence_breach = zone  # another zone of the same breach

    # ---- FENCE_STATUS ----------------------------------------------------------------------
    def fence_status_msg(self) -> Any | None:
        """FENCE_STATUS (162) while a fence is stored, else None (nothing to report)."""
        if self.fence.empty:
            return None
        breached = self.fence_breach is not None
        return mav.MAVLink_fence_status_message(
            int(breached), self.fence_breaches & 0xFFFF,
            mav.FENCE_BREACH_BOUNDARY if breached else mav.FENCE_BREACH_NONE,
            self.fence_breach_ms, mav.FENCE_MITIGATE_NONE if not breached
            else mav.FENCE_MITIGATE_UNKNOWN)

