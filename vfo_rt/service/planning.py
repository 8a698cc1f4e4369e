"""Planning a mission for the service: every upload, re-plan and restore goes through
`mission_plan.prepare_mission` (route, corridor/eta shaping, predicted path) from the rover's
pose, and under way toward the item driving goes on toward.

The predicted path decides an upload only where something checks it: the corridor or
auto-eta shaping, or an enabled fence with zones. Otherwise the upload is answered as soon as
its route is built (2 ms for 500 way-points, where the prediction takes about 0.2 s), and the
prediction, whose figures only make the upload report (STATUSTEXT), runs afterwards beside
the loop; the report follows when it is in (job_protocols). A re-plan after a parameter
change does the same, so it no longer stops the control ticks for a prediction.

Stopped, an upload is planned at once, in the loop. Under way it is planned beside the loop
(one worker thread), so the control ticks go on while it runs (the prediction: 60 ms for a
20-way-point mission, about 0.3 s with the corridor or auto-eta): the mission server gets a
`Planning` (its `Pending`) and answers the upload when it is done. The fence check and the
swap still run in the loop's thread, in `Planning.result()`.

`MissionPlanning` is a base of `Pilot` and uses the parts the service wires (declared below).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.mission_plan import (
    Prepared,
    predict_prepared,
    prediction_texts,
    prepare_mission,
)
from vfo_rt.mavlink.mission_server import MissionRejected, MissionServer
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mavlink.types import Outgoing, statustext
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import Route, RouteError
from vfo_rt.service.driving import Driving

log = logging.getLogger("vfo_rt.service.planning")


@dataclass
class _Report:
    """An upload report waiting for its prediction (see the module's docstring)."""

    prep: Prepared  # the plan as installed, not yet predicted
    skip: int  # texts not to say (a re-plan says its own first line)
    say: bool = True  # False: only kept (a mission restored at start is not reported)
    fut: Future[Prepared] | None = None  # the prediction, once asked for


class MissionPlanning:
    # wired by the service (and Pilot)
    fw: FirmwareSide
    params: ParamStore
    missions: MissionServer
    drive: Driving
    route: Route | None
    saved_origin: tuple[float, float] | None
    _prepared: Prepared | None
    _planner: Executor | None
    _planning_mode: str  # ServiceConfig.planning
    _outbox: list[Outgoing]
    _report: _Report | None  # the upload report waiting for its prediction
    # Fencing's
    _fence_check: Callable[[Prepared], None]
    _fence_guards: Callable[[], bool]  # would a fence check the predicted path now?

    def _validate_upload(self, items: list[MissionItem]) -> Route | Planning:
        """The mission server's validator. Under way the planning (prediction, shaping: up to
        a few hundred ms) runs beside the loop, so the control ticks go on; the upload is
        answered when it is done. Stopped, it is planned at once."""
        if self._under_way_seq() is None:
            return self._validate_mission(items)
        start, origin = self._plan_inputs()
        fut = self._executor().submit(prepare_mission, list(items), self.params.snapshot(),
                                      origin, start, predict=self._fence_guards(),
                                      current_seq=self._under_way_seq())
        return Planning(fut, self._planned)

    def _executor(self) -> Executor:
        """The planning worker (one thread; inline in sans-IO tests), made on first use."""
        if self._planner is None:
            self._planner = (InlineExecutor() if self._planning_mode == "inline" else
                             ThreadPoolExecutor(max_workers=1, thread_name_prefix="vfo-plan"))
        return self._planner

    def _plan_inputs(self) -> tuple[tuple[float, float, float] | None, tuple[float, float] | None]:
        """(start pose, origin) a plan starts from: the current pose (None before odometry:
        home) and the firmware's origin (before it tells one, the one the mission was planned
        with stands in)."""
        odom = self.fw.odom
        start = (odom.theta_rad, odom.x_m, odom.y_m) if odom else None
        return start, self.fw.origin_latlon or self.saved_origin

    def _validate_mission(self, items: list[MissionItem]) -> Route:
        """Plan and shape (mission_plan.prepare_mission) from the current pose, or home when
        the firmware has not told it; predicted now only where the answer depends on it."""
        start, origin = self._plan_inputs()
        try:
            prep = prepare_mission(items, self.params.snapshot(), origin, start,
                                   predict=self._fence_guards(),
                                   current_seq=self._under_way_seq())
        except RouteError as exc:
            raise MissionRejected(exc.result, exc.message, exc.seq) from exc
        return self._planned(prep)

    def _planned(self, prep: Prepared) -> Route:
        self._fence_check(prep)  # its predicted path must stay inside the fence
        self._prepared = prep
        return prep.route

    def _under_way_seq(self) -> int | None:
        """The item driving goes on toward across a new plan (None: not under way)."""
        return self.missions.current_seq if self.drive.under_way else None

    def _active_prepared(self, fresh: bool = False) -> Prepared | None:
        """The active mission's plan and prediction; fresh (or none kept for it, or kept
        without its prediction yet): planned again with the current parameters, without
        installing anything. None: no mission, or it no longer plans."""
        if self.route is None or self.route.plan is None:
            return None
        prep = self._prepared
        if fresh or prep is None or prep.route is not self.route or prep.prediction is None:
            start, origin = self._plan_inputs()
            try:
                prep = prepare_mission(self.route.items, self.params.snapshot(), origin, start,
                                       current_seq=self._under_way_seq())
            except RouteError:
                return None
        return prep

    def _prediction_texts(self, route: Route) -> list[str]:
        prep = self._prepared
        if prep is not None and prep.route is route:
            return prediction_texts(prep)
        return [f"Mission: {route.n_waypoints} WP"]

    def _say_report(self, route: Route, skip: int = 0, say: bool = True) -> None:
        """The upload report for the mission just made active (`route`), less its first
        `skip` texts: at once when its plan was predicted, else once the prediction done
        beside the loop is in (poll_report). say=False: the prediction is made and kept (for
        the fence checks to come), nothing said."""
        prep = self._prepared
        if route.plan is None or prep is None or prep.route is not route \
                or prep.prediction is not None:
            if say:
                self._say(self._prediction_texts(route)[skip:])
            return
        self._report = _Report(prep, skip, say)
        if self._planning_mode == "inline":  # asked for and said at once, as before
            self.poll_report()
            self.poll_report()

    def poll_report(self) -> None:
        """Ask for the waiting report's prediction, or say the report once it is in
        (job_protocols calls this). Asked for here, not in the swap, so the worker does not
        start on it while the upload's answer waits to go out. A report made moot by another
        mission is dropped; its prediction, already begun, runs out in the worker."""
        rep = self._report
        if rep is None:
            return
        if rep.fut is None:
            rep.fut = self._executor().submit(predict_prepared, rep.prep)
            return
        if not rep.fut.done():
            return
        self._report = None
        if self.route is not rep.prep.route:
            return  # another mission is active: this report is of nothing driven
        try:
            prep = rep.fut.result()
        except Exception as exc:  # noqa: BLE001 - the mission stands; only its report is lost
            log.exception("predicting the mission failed")
            self._outbox += statustext(mav.MAV_SEVERITY_WARNING, f"No prediction: {exc}")
            return
        if self._prepared is rep.prep:
            self._prepared = prep
        if rep.say:
            self._say(prediction_texts(prep)[rep.skip:])

    def _say(self, texts: list[str]) -> None:
        for text in texts:
            self._outbox += statustext(mav.MAV_SEVERITY_INFO, text)


class Planning:
    """An upload being planned beside the loop: the mission server's Pending. result() runs
    in the loop's thread (the fence check, the swap), once the plan is done."""

    def __init__(self, fut: Future[Prepared], finish: Callable[[Prepared], Route]) -> None:
        self._fut = fut
        self._finish = finish

    def done(self) -> bool:
        return self._fut.done()

    def result(self) -> Route:
        try:
            prep = self._fut.result()
        except RouteError as exc:
            raise MissionRejected(exc.result, exc.message, exc.seq) from exc
        return self._finish(prep)


class InlineExecutor(Executor):
    """Runs what is submitted at once and hands back its finished Future: the planning path
    of a worker thread, without the thread (deterministic, for sans-IO tests)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed over, as a thread's Future does
            fut.set_exception(exc)
        return fut
