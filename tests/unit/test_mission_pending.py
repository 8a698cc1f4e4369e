"""MissionServer with a validator that answers later (a Pending: the service plans uploads
made under way beside its loop): the upload stays open, the ACK comes from poll()."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_mission_protocol import OTHER, VEH, Harness, acks, items, texts, upload
from vfo_rt.mavlink.mission_server import MissionRejected
from vfo_rt.mission.items import to_mission_item_int


class Later:
    """A Pending whose outcome the test decides."""

    def __init__(self, outcome: object) -> None:
        self.ready = False
        self.outcome = outcome
        self.taken = 0

    def done(self) -> bool:
        return self.ready

    def result(self) -> object:
        self.taken += 1
        if isinstance(self.outcome, Exception):
            raise self.outcome
        return self.outcome


class PendingHarness(Harness):
    """The validator answers with `self.answer(items)`: at once, or a Later."""

    def __init__(self) -> None:
        super().__init__()
        self.answer = lambda its: ("plan", len(its))

    def validate(self, its):  # type: ignore[override]
        return self.answer(its)


def test_the_ack_waits_for_the_plan_and_the_old_mission_stays_until_then():
    h = PendingHarness()
    upload(h, items(3))
    old = h.server.mission
    later = Later(("plan", 5))
    h.answer = lambda its: later
    its = items(5, base=40.0)
    assert upload(h, its) == []  # every item in, no answer yet
    assert h.server.mission == old and h.server.upload_peer is not None
    # the client repeats its last item (no ACK yet): nothing, and nothing re-requested
    assert h.send(to_mission_item_int(its[4], *VEH)) == []
    assert h.server.poll(10.0) == []  # no retries, no timeout while the plan is worked out
    assert h.server.mission == old
    later.ready = True
    out = h.server.poll(10.1)
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED] and later.taken == 1
    assert len(h.server.mission) == 5 and h.replaced[-1][1] == ("plan", 5)
    assert h.server.upload_peer is None and h.server.poll(10.2) == []


def test_a_refusal_worked_out_later_keeps_the_old_mission():
    h = PendingHarness()
    upload(h, items(3))
    old = h.server.mission
    later = Later(MissionRejected(mav.MAV_MISSION_DENIED, "corridor 0.1 m cannot be kept"))
    h.answer = lambda its: later
    assert upload(h, items(4, base=40.0)) == []
    later.ready = True
    out = h.server.poll(1.0)
    assert acks(out) == [mav.MAV_MISSION_DENIED]
    assert texts(out) == "Mission rejected: corridor 0.1 m cannot be kept"
    assert h.server.mission == old and len(h.replaced) == 1


def test_while_deciding_others_are_busy_and_the_same_client_may_start_again():
    h = PendingHarness()
    later = Later(("plan", 3))
    h.answer = lambda its: later
    assert upload(h, items(3)) == []
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 2), src=OTHER)
    assert acks(out) == [mav.MAV_MISSION_DENIED] and "busy" in texts(out)
    # the uploader starts over: the first decision is dropped, never applied
    h.answer = lambda its: ("plan", len(its))
    out = upload(h, items(2, base=40.0))
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED] and len(h.server.mission) == 2
    later.ready = True
    assert h.server.poll(1.0) == [] and later.taken == 0
    assert h.replaced[-1][1] == ("plan", 2)
