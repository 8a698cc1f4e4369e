"""The driving state machine alone (vfo_rt.service.driving): every row of its table, what it
says to events a state does not take, and the properties the service reads from it."""

from __future__ import annotations

from enum import Enum

import pytest

from vfo_rt.mavlink import modes
from vfo_rt.service.driving import (
    REGIONS,
    TABLE,
    Driving,
    Engagement,
    Event,
    Odometry,
    Phase,
    Refused,
    Stop,
)

ROWS = sorted(TABLE.items(), key=lambda kv: (type(kv[0][0]).__name__, kv[0][0].name, kv[0][1].name))


def _machine(state: Enum, event: Event) -> Driving:
    """A machine in `state`, its other regions in the first state that does not refuse
    `event` (so that the row under test is the one that answers)."""
    others = [next(s for s in region if (st := TABLE.get((s, event))) is None or st.refuse is None)
              for region in REGIONS if not isinstance(state, region)]
    return Driving(*others, state)


def _region_state(d: Driving, region: type[Enum]) -> Enum:
    return next(s for s in d.states if isinstance(s, region))


@pytest.mark.parametrize(("key", "step"), ROWS,
                         ids=[f"{k[0].name}-{k[1].name}" for k, _ in ROWS])
def test_every_row(key: tuple[Enum, Event], step) -> None:
    state, event = key
    d = _machine(state, event)
    before = d.states
    if step.refuse is not None:
        with pytest.raises(Refused, match=step.refuse):
            d.handle(event)
        assert d.states == before  # a refusal changes nothing, in any region
        assert d.refusal(event) == step.refuse
        return
    assert d.refusal(event) is None
    actions = d.handle(event)
    assert _region_state(d, type(state)) == (step.to if step.to is not None else state)
    if step.action is not None:
        assert step.action in actions


def test_table_is_consistent() -> None:
    for (state, event), step in TABLE.items():
        assert type(state) in REGIONS and isinstance(event, Event)
        if step.to is not None:  # a row moves its own region only
            assert type(step.to) is type(state)
        assert step.refuse is None or (step.to is None and step.action is None)


def test_a_refusal_in_one_region_stops_every_region() -> None:
    d = Driving()
    d.handle(Event.SET_GUIDED)
    assert d.stop is Stop.GUIDED and d.mode == modes.GUIDED
    with pytest.raises(Refused, match="AUTO: no mission"):
        d.handle(Event.SET_AUTO)
    assert d.stop is Stop.GUIDED and d.phase is Phase.NO_MISSION
    # The first refusing region (Phase before Engagement) gives the answer.
    assert d.refusal(Event.MISSION_START) == "Mission start: no mission"
    d.handle(Event.NEW_MISSION)
    assert d.refusal(Event.MISSION_START) == "Mission start: not armed"


def test_an_event_without_a_row_is_ignored() -> None:
    d = Driving()
    d.handle(Event.NEW_MISSION)
    before = d.states
    assert d.handle(Event.STEPPED) == [] and d.states == before  # not in AUTO: no step
    assert d.handle(Event.COMPLETED) == [] and d.states == before
    assert d.handle(Event.ODOM_BACK) == [] and d.states == before  # odometry was never lost


def test_a_drive_through_the_states() -> None:
    d = Driving()
    assert (d.mode, d.armed, d.driving, d.has_mission) == (modes.HOLD, False, False, False)
    d.handle(Event.NEW_MISSION)
    assert d.phase is Phase.READY and d.has_mission and not d.stepped
    assert d.handle(Event.ARM) == ["request_arm"] and not d.armed
    assert d.engagement is Engagement.ARMING
    assert d.handle(Event.FW_ENGAGED) == ["engaged"] and d.armed
    assert d.handle(Event.SET_AUTO) == ["start_current"]
    assert d.mode == modes.AUTO and d.driving and not d.under_way
    d.handle(Event.STEPPED)
    assert d.phase is Phase.AUTO_LIVE and d.under_way and d.stepped
    assert d.handle(Event.ODOM_LOST) == ["odom_lost"] and d.odom_lost and d.driving
    assert d.handle(Event.ODOM_BACK) == ["odom_back"] and not d.odom_lost
    assert d.handle(Event.SET_HOLD) == ["hold"]
    assert d.phase is Phase.PAUSED and d.mode == modes.HOLD and d.armed and not d.driving
    assert d.handle(Event.SET_AUTO) == ["resume"] and d.phase is Phase.AUTO_LIVE
    # The firmware restarts: the service drops arming; the next AUTO starts over.
    d.handle(Event.FW_RESTARTED)
    assert d.phase is Phase.AUTO_STALE and d.driving
    assert d.handle(Event.DROP_ARM) == ["hold", "disarm"]
    assert d.phase is Phase.STALE and not d.armed and d.stepped
    with pytest.raises(Refused):
        d.handle(Event.DROP_ARM)  # nothing left to drop
    d.handle(Event.ARM)
    d.handle(Event.FW_ENGAGED)
    assert d.handle(Event.SET_AUTO) == ["start_current"] and d.phase is Phase.AUTO_READY
    d.handle(Event.STEPPED)
    assert d.handle(Event.COMPLETED) == ["complete"]
    assert d.mission_done and d.mode == modes.HOLD and not d.driving and d.stepped
    assert d.handle(Event.SET_AUTO) == ["restart"] and not d.mission_done
    assert d.handle(Event.CLEAR) == ["hold"]
    assert d.phase is Phase.NO_MISSION and d.mode == modes.HOLD and d.armed


def test_guided_is_kept_until_auto() -> None:
    d = Driving()
    d.handle(Event.NEW_MISSION)
    d.handle(Event.SET_GUIDED)
    d.handle(Event.DISARM)
    assert d.mode == modes.GUIDED and d.engagement is Engagement.DISARMED
    d.handle(Event.SET_AUTO)
    d.handle(Event.STOP)  # a failsafe leaves AUTO for HOLD, not for the GUIDED of before
    assert d.mode == modes.HOLD and d.phase is Phase.READY
    assert d.odometry is Odometry.OK


def test_arming_waits_for_the_autopilot_and_shows_neither_armed_nor_auto() -> None:
    d = Driving()
    d.handle(Event.NEW_MISSION)
    d.handle(Event.SET_AUTO)  # AUTO selected while disarmed, as on ArduPilot
    assert d.mode == modes.AUTO and not d.armed
    assert d.handle(Event.ARM) == ["request_arm"]
    assert (d.armed, d.driving, d.mode) == (False, False, modes.HOLD)
    assert d.handle(Event.ARM) == []  # asked again while waiting: nothing new
    assert d.handle(Event.FW_REFUSED) == ["arm_refused"]
    assert d.engagement is Engagement.DISARMED and d.mode == modes.AUTO and not d.armed
    d.handle(Event.ARM)
    assert d.handle(Event.FW_ENGAGED) == ["engaged"]
    assert d.armed and d.driving and d.mode == modes.AUTO


def test_a_pilot_taking_the_autopilot_out_of_guided_stops_and_auto_resumes() -> None:
    d = Driving(Engagement.ARMED)
    d.handle(Event.NEW_MISSION)
    d.handle(Event.SET_AUTO)
    d.handle(Event.STEPPED)
    assert d.handle(Event.FW_LEFT_GUIDED) == ["hold", "overridden"]
    assert d.engagement is Engagement.OVERRIDDEN and d.phase is Phase.PAUSED
    assert (d.armed, d.driving, d.mode) == (False, False, modes.HOLD)
    assert d.handle(Event.SET_AUTO) == ["resume", "reengage"]
    assert d.phase is Phase.AUTO_LIVE and d.mode == modes.HOLD and not d.driving
    assert d.handle(Event.FW_ENGAGED) == ["engaged"]
    assert d.driving and d.mode == modes.AUTO and d.stepped
    # the pilot disarms it on the RC while it is out of GUIDED: nothing is commanded
    d.handle(Event.FW_LEFT_GUIDED)
    assert d.handle(Event.DROP_ARM) == [] and d.engagement is Engagement.DISARMED


def test_every_event_in_every_state_combination_matches_the_table_walk() -> None:
    """handle() answers events no current state has a row for without walking the table: the
    result (actions, refusal, states, on_change calls) must be the walk's in every case."""
    import itertools

    def walk(d: Driving, event: Event) -> tuple:
        steps = [TABLE.get((s, event)) for s in d.states]
        for step in steps:
            if step is not None and step.refuse is not None:
                return ("refused", step.refuse)
        return ("actions", [st.action for st in steps if st is not None and st.action])

    for combo in itertools.product(*REGIONS):
        for event in Event:
            d = Driving(*combo)
            changes: list[tuple] = []
            d.on_change = lambda a, b, e, c=changes: c.append((a, b, e))
            want = walk(Driving(*combo), event)
            try:
                got: tuple = ("actions", d.handle(event))
            except Refused as exc:
                got = ("refused", str(exc))
            assert got == want
            moved = [(s, st.to) for s in combo
                     if (st := TABLE.get((s, event))) is not None and st.to is not None]
            if got[0] == "refused" or not moved:
                assert d.states == combo and (got[0] == "refused" or not changes)


def test_members_hash_by_identity_and_still_look_up_by_value() -> None:
    from vfo_rt.service.driving import REGIONS, Event

    for cls in (*REGIONS, Event):
        for m in cls:
            assert hash(m) == object.__hash__(m)
            assert cls(m.value) is m and {m: 1}[cls(m.value)] == 1
            assert {cls(m.value)} == {m}
