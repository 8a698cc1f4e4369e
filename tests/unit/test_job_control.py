"""Pilot.job_control (driving's states read as attributes, the settle check only when DONE,
STEPPED handed to the driving table only in the phases with a row for it) against the version
before it, kept here verbatim as the reference, in every combination of the states it reads;
both run on the same fakes and must do the same things in the same order (a handle() that
changes no state and returns no action is not a thing done).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from types import SimpleNamespace
from typing import Any

import pytest

from vfo_rt.mavlink.types import statustext
from vfo_rt.service.driving import (
    STEPPED_ROW_PHASES,
    Driving,
    Engagement,
    Event,
    Geofence,
    Odometry,
    Phase,
    Refused,
    Stop,
)
from vfo_rt.service.pilot import SEV_INFO, Pilot


def reference_job_control(self: Any, loop_s: float, wall_s: float) -> None:
    """Pilot.job_control as it was (before issue 17's second round)."""
    odom = self.fw.odom
    if odom is None:
        return
    age = wall_s - odom.wall_s
    ctl = self.ctl
    d = self.drive
    holds = ctl is not None and ctl.config.settle_s > 0.0
    holding = holds and d.armed and d.phase is Phase.DONE
    fresh = self._odom_stale_s(odom, wall_s) <= self._odom_tmo
    if ctl is not None and (d.driving or holding) and not d.odom_lost and fresh:
        seq = self.fw.odom_seq
        if seq != self._stepped_seq:
            self._stepped_seq = seq
            if self._announce is not None:
                self._outbox += statustext(SEV_INFO, self._announce)
                self._announce = None
            d.handle(Event.STEPPED)
            u1, u2 = ctl.step(odom.t_s, odom.theta_rad, odom.x_m, odom.y_m)
            st = ctl.status
            if len(st.passed) != self._reported_passes or st.complete:
                self._report_progress()
                if d.mission_done and not holds:
                    u1 = u2 = 0.0
            self.last_u = (u1, u2)
            if self._control_log is not None:
                self._log_tick(odom)
        else:
            u1, u2 = self.last_u
    else:
        u1 = u2 = 0.0
        self.last_u = (0.0, 0.0)
    if d.armed or d.engagement is Engagement.ARMING or self._answer_always:
        self.vehicle.send(self.fw.setpoint(u1, u2, odom.time_boot_ms))
        self.counters.setpoints += 1
    self.odom_age.append(age)


class FakePilot:
    """What job_control reads and calls, each call written to `log`."""

    _odom_stale_s = Pilot._odom_stale_s

    def __init__(self, case: dict[str, Any]) -> None:
        self.log: list[Any] = []
        log = self.log
        self.drive = Driving(case["phase"], case["engagement"], case["odometry"])
        d = self.drive
        real_handle = d.handle

        def handle(e: Event) -> list[str]:  # logged when it does something (STEPPED mostly not)
            before = d.states
            actions = real_handle(e)
            if actions or d.states != before:
                log.append(("handle", e, before, d.states, actions))
            return actions
        d.handle = handle  # type: ignore[method-assign]
        self.fw = SimpleNamespace(
            odom=None if case["no_odom"] else SimpleNamespace(
                wall_s=10.0 - case["age_s"], t_s=3.0, theta_rad=0.1, x_m=1.0, y_m=2.0,
                time_boot_ms=3000),
            odom_seq=7,
            setpoint=lambda u1, u2, t: ("setpoint", u1, u2, t))
        status = SimpleNamespace(passed=[(0, 1, 1.0)] * case["passed"], complete=case["complete"])
        self.ctl = None if case["no_ctl"] else SimpleNamespace(
            config=SimpleNamespace(settle_s=case["settle_s"]), status=status,
            step=lambda *a: (log.append(("step", a)), (0.5, 0.25))[1])
        self.vehicle = SimpleNamespace(connected=case["connected"],
                                       send=lambda m: log.append(("send", m)))
        self._vehicle_clock = case["vehicle_clock"]
        self._odom_tmo = 0.5
        self._stepped_seq = 7 if case["held"] else 6
        self._announce = "Mission started" if case["announce"] else None
        self._outbox: list[Any] = []
        self._reported_passes = 0
        self.last_u = (0.3, 0.2)
        self._control_log = object() if case["control_log"] else None
        self.counters = SimpleNamespace(setpoints=0)
        self.odom_age: deque[float] = deque()
        self._answer_always = case["answer_always"]
        self._complete_to = case["complete_to"]

    def _report_progress(self) -> None:
        self.log.append("report_progress")
        if self._complete_to is not None:  # the COMPLETED event's effect on the regions
            self.drive.phase, self.drive.engagement = self._complete_to

    def _log_tick(self, odom: Any) -> None:
        self.log.append("log_tick")

    def seen(self) -> tuple:
        d = self.drive
        return (self.log, [(o.msg.get_type(), o.msg.text, o.dest) for o in self._outbox], self.last_u,
                self._stepped_seq, self._announce, self.counters.setpoints, list(self.odom_age),
                (d.phase, d.engagement, d.odometry))


AXES = {
    "phase": list(Phase),
    "engagement": list(Engagement),
    "odometry": list(Odometry),
    "no_odom": [False, True],
    "no_ctl": [False, True],
    "settle_s": [0.0, 2.0],
    "vehicle_clock": [False, True],
    "connected": [True, False],
    "age_s": [0.0, 0.5, 0.75, math.inf],
    "held": [False, True],
    "announce": [False, True],
    "passed": [0, 1],
    "complete": [False, True],
    "control_log": [False, True],
    "answer_always": [False, True],
    "complete_to": [None, (Phase.DONE, Engagement.ARMED), (Phase.DONE, Engagement.DISARMED)],
}
# the axes that matter only together with the main ones are crossed with them in pairs
MAIN = ("phase", "engagement", "odometry", "settle_s", "held", "answer_always")


def _cases() -> list[dict[str, Any]]:
    base = {k: v[0] for k, v in AXES.items()}
    out = []
    for main in itertools.product(*(AXES[k] for k in MAIN)):
        case = dict(base, **dict(zip(MAIN, main)))
        out.append(case)
        for k, values in AXES.items():
            if k not in MAIN:
                out += [dict(case, **{k: v}) for v in values[1:]]
        # the events of a finished mission, after a step that completed it
        out += [dict(case, complete=True, complete_to=v) for v in AXES["complete_to"]]
    return out


CASES = _cases()


def test_the_cases_cover_each_branch() -> None:
    seen = set()
    for case in CASES:
        p = FakePilot(case)
        Pilot.job_control(p, 10.0, 10.0)  # type: ignore[arg-type]
        seen |= {e if isinstance(e, str) else e[0] for e in p.log}
    assert seen == {"handle", "step", "send", "report_progress", "log_tick"}


@pytest.mark.parametrize("chunk", range(8))
def test_same_calls_and_state_as_the_reference(chunk: int) -> None:
    for case in CASES[chunk::8]:
        ref, new = FakePilot(case), FakePilot(case)
        reference_job_control(ref, 10.0, 10.0)
        Pilot.job_control(new, 10.0, 10.0)  # type: ignore[arg-type]
        assert new.seen() == ref.seen(), case


def test_stepped_changes_nothing_outside_the_phases_with_a_row_for_it() -> None:
    # What lets job_control skip handle(STEPPED) there: in every combination of the regions.
    assert STEPPED_ROW_PHASES and all(isinstance(s, Phase) for s in STEPPED_ROW_PHASES)
    for states in itertools.product(Phase, Engagement, Odometry, Stop, Geofence):
        d = Driving(*states)
        before = d.states
        try:
            actions = d.handle(Event.STEPPED)
        except Refused:
            assert states[0] in STEPPED_ROW_PHASES
            continue
        if states[0] not in STEPPED_ROW_PHASES:
            assert actions == [] and d.states == before, states
