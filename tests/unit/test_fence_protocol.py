"""MissionServer with MAV_MISSION_TYPE_FENCE registered: the mission's upload machine (retries,
timeouts, atomic replace) for the fence, download and clear, RALLY still the empty plan; fed
messages through a real pack/parse and a fake clock."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.mission_server import (
    ITEM_TIMEOUT_S,
    MAX_RETRIES,
    MissionRejected,
    MissionServer,
)
from vfo_rt.mavlink.types import Outgoing
from vfo_rt.mission.items import MissionItem, from_mavlink, to_mission_item, to_mission_item_int

VEH = (1, 1)
GCS = (255, 190)
OTHER = (254, 0)
FENCE = mav.MAV_MISSION_TYPE_FENCE
MISSION = mav.MAV_MISSION_TYPE_MISSION
RALLY = mav.MAV_MISSION_TYPE_RALLY
INC = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION


def wire(msg, src=GCS):
    buf = msg.pack(mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
    (parsed,) = mav.MAVLink(None).parse_buffer(buf)
    return parsed


def fence_items(n: int = 4, lat0: float = -35.0) -> list[MissionItem]:
    return [MissionItem(seq=i, frame=mav.MAV_FRAME_GLOBAL, command=INC, param1=n,
                        x=lat0 + 1e-4 * (i in (1, 2)), y=149.0 + 1e-4 * (i in (2, 3)),
                        mission_type=FENCE) for i in range(n)]


def mission_items(n: int = 3) -> list[MissionItem]:
    return [MissionItem(seq=i, frame=mav.MAV_FRAME_GLOBAL, command=mav.MAV_CMD_NAV_WAYPOINT,
                        x=-35.0 + i * 1e-5, y=149.0) for i in range(n)]


def stored(its: list[MissionItem]) -> list[MissionItem]:
    return [from_mavlink(wire(to_mission_item_int(it, *VEH))) for it in its]


class Rig:
    def __init__(self) -> None:
        self.fences: list[list[MissionItem]] = []
        self.missions: list[list[MissionItem]] = []
        self.fence_clears = 0
        self.refuse_fence: str | None = None
        self.server = MissionServer(*VEH, lambda its: "plan", self._replace_mission)
        self.server.register_plan(FENCE, "Fence", self._validate, self._replace, self._clear)

    def _replace_mission(self, its, plan):
        self.missions.append(its)

    def _validate(self, its):
        assert all(it.mission_type == FENCE for it in its)
        if self.refuse_fence:
            raise MissionRejected(mav.MAV_MISSION_INVALID, self.refuse_fence, 2)
        return ("fence", len(its))

    def _replace(self, its, fence):
        assert fence == ("fence", len(its))
        self.fences.append(its)

    def _clear(self):
        self.fence_clears += 1

    def send(self, msg, now=0.0, src=GCS) -> list[Outgoing]:
        return self.server.handle(wire(msg, src), now)

    def upload(self, its, mtype=FENCE, now=0.0, src=GCS, legacy=False) -> list[Outgoing]:
        out = self.send(mav.MAVLink_mission_count_message(*VEH, len(its), mtype), now, src)
        for _ in range(len(its) + 1):
            reqs = [o for o in out if o.msg.get_type().startswith("MISSION_REQUEST")]
            if not reqs:
                return out
            assert reqs[0].msg.mission_type == mtype and reqs[0].dest == src
            enc = to_mission_item if legacy else to_mission_item_int
            out = self.send(enc(its[reqs[0].msg.seq], *VEH), now, src)
        return out


def acks(out):
    return [(o.msg.type, o.msg.mission_type) for o in out if o.msg.get_type() == "MISSION_ACK"]


def texts(out):
    return " | ".join(o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT")


def test_fence_upload_is_stored_apart_from_the_mission():
    r = Rig()
    r.upload(mission_items(), MISSION)
    out = r.upload(fence_items())
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, FENCE)]
    assert r.server.plan(FENCE) == stored(fence_items()) and r.fences == [stored(fence_items())]
    assert r.server.mission == stored(mission_items()) and r.server.current_seq == 1
    assert r.server.plan(RALLY) == []


def test_fence_download_gives_its_items_with_their_type():
    r = Rig()
    r.upload(fence_items())
    (o,) = r.send(mav.MAVLink_mission_request_list_message(*VEH, FENCE))
    assert (o.msg.count, o.msg.mission_type) == (4, FENCE)
    (o,) = r.send(mav.MAVLink_mission_request_int_message(*VEH, 2, FENCE))
    assert o.msg.get_type() == "MISSION_ITEM_INT" and o.msg.mission_type == FENCE
    assert o.msg.current == 0 and from_mavlink(o.msg) == stored(fence_items())[2]
    (o,) = r.send(mav.MAVLink_mission_request_message(*VEH, 1, FENCE))  # legacy float item
    assert o.msg.get_type() == "MISSION_ITEM" and o.msg.command == INC
    out = r.send(mav.MAVLink_mission_request_int_message(*VEH, 4, FENCE))
    assert acks(out) == [(mav.MAV_MISSION_INVALID_SEQUENCE, FENCE)] and "Fence has no item 4" in texts(out)
    (o,) = r.send(mav.MAVLink_mission_request_list_message(*VEH, MISSION))
    assert o.msg.count == 0  # the mission is not the fence


def test_refused_fence_keeps_the_previous_one_and_says_why():
    r = Rig()
    r.upload(fence_items())
    r.refuse_fence = "predicted path leaves it"
    out = r.upload(fence_items(5, lat0=-36.0))
    assert acks(out) == [(mav.MAV_MISSION_INVALID, FENCE)]
    assert texts(out) == "Fence rejected: item 2: predicted path leaves it"
    assert r.server.plan(FENCE) == stored(fence_items()) and len(r.fences) == 1


def test_fence_upload_timeout_retries_then_cancels_keeping_the_old_fence():
    r = Rig()
    r.upload(fence_items())
    new = fence_items(5, lat0=-36.0)
    r.send(mav.MAVLink_mission_count_message(*VEH, 5, FENCE))
    r.send(to_mission_item_int(new[0], *VEH))  # then silence
    now, resent = 0.0, []
    for _ in range(40):
        now += ITEM_TIMEOUT_S / 2
        resent += r.server.poll(now)
    reqs = [o.msg for o in resent if o.msg.get_type() == "MISSION_REQUEST_INT"]
    assert len(reqs) == MAX_RETRIES and all(m.seq == 1 and m.mission_type == FENCE for m in reqs)
    assert acks(resent) == [(mav.MAV_MISSION_OPERATION_CANCELLED, FENCE)]
    assert "Fence upload timed out at item 1 of 5" in texts(resent)
    assert r.server.plan(FENCE) == stored(fence_items()) and r.server.upload_peer is None


def test_partial_fence_upload_then_a_mission_upload_changes_no_fence():
    r = Rig()
    r.upload(fence_items())
    r.send(mav.MAVLink_mission_count_message(*VEH, 5, FENCE))
    r.send(to_mission_item_int(fence_items(5)[0], *VEH))
    # The same peer starting another transfer restarts; its mission items go to the mission.
    out = r.upload(mission_items(), MISSION)
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, MISSION)]
    assert r.server.plan(FENCE) == stored(fence_items()) and len(r.fences) == 1


def test_items_of_the_other_type_during_an_upload_are_ignored():
    r = Rig()
    r.send(mav.MAVLink_mission_count_message(*VEH, 4, FENCE))
    wrong = to_mission_item_int(mission_items()[0], *VEH)  # mission_type 0 mid fence upload
    assert r.send(wrong) == []
    out = r.upload(fence_items())
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, FENCE)] and r.server.mission == []


def test_busy_for_another_peer_whatever_the_type():
    r = Rig()
    r.send(mav.MAVLink_mission_count_message(*VEH, 4, FENCE))
    out = r.send(mav.MAVLink_mission_count_message(*VEH, 3, MISSION), src=OTHER)
    assert acks(out) == [(mav.MAV_MISSION_DENIED, MISSION)] and "busy" in texts(out)
    out = r.send(mav.MAVLink_mission_count_message(*VEH, 3, FENCE), src=OTHER)
    assert acks(out) == [(mav.MAV_MISSION_DENIED, FENCE)] and "Fence upload refused" in texts(out)


def test_lost_ack_is_repeated_for_the_fence():
    r = Rig()
    its = fence_items()
    r.upload(its)
    out = r.send(to_mission_item_int(its[-1], *VEH))  # the client re-sends its last item
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, FENCE)] and len(r.fences) == 1


def test_legacy_float_items_for_the_fence():
    r = Rig()
    out = r.upload(fence_items(), legacy=True)
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, FENCE)]
    assert [it.command for it in r.server.plan(FENCE)] == [INC] * 4


def test_clear_fence_count_zero_and_clear_all():
    r = Rig()
    r.upload(mission_items(), MISSION)
    r.upload(fence_items())
    out = r.send(mav.MAVLink_mission_clear_all_message(*VEH, FENCE))
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, FENCE)] and r.fence_clears == 1
    assert r.server.plan(FENCE) == [] and len(r.server.mission) == 3
    r.upload(fence_items())
    out = r.send(mav.MAVLink_mission_count_message(*VEH, 0, FENCE))
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, FENCE)] and r.fence_clears == 2
    r.upload(fence_items())
    out = r.send(mav.MAVLink_mission_clear_all_message(*VEH, mav.MAV_MISSION_TYPE_ALL))
    assert acks(out) == [(mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_ALL)]
    assert r.server.plan(FENCE) == [] and r.server.mission == [] and r.fence_clears == 3


def test_rally_stays_the_empty_plan():
    r = Rig()
    out = r.send(mav.MAVLink_mission_count_message(*VEH, 2, RALLY))
    assert acks(out) == [(mav.MAV_MISSION_UNSUPPORTED, RALLY)] and "rally" in texts(out)
    assert acks(r.send(mav.MAVLink_mission_count_message(*VEH, 0, RALLY))) == [
        (mav.MAV_MISSION_ACCEPTED, RALLY)]
    (o,) = r.send(mav.MAVLink_mission_request_list_message(*VEH, RALLY))
    assert o.msg.count == 0


def test_unregistered_fence_is_the_empty_plan_as_before():
    s = MissionServer(*VEH, lambda its: None, lambda its, p: None)
    out = s.handle(wire(mav.MAVLink_mission_count_message(*VEH, 3, FENCE)), 0.0)
    assert [o.msg.type for o in out if o.msg.get_type() == "MISSION_ACK"] == [
        mav.MAV_MISSION_UNSUPPORTED]


def test_restore_a_fence():
    r = Rig()
    r.server.restore(fence_items(), mtype=FENCE)
    assert r.server.plan(FENCE) == fence_items() and r.server.mission == []
    (o,) = r.send(mav.MAVLink_mission_request_list_message(*VEH, FENCE))
    assert o.msg.count == 4


def test_a_fence_over_its_own_limit_is_refused_at_the_count():
    r = Rig()
    r.server.register_plan(FENCE, "Fence", r._validate, r._replace, r._clear, max_items=8)
    out = r.send(mav.MAVLink_mission_count_message(*VEH, 9, FENCE))
    assert acks(out) == [(mav.MAV_MISSION_NO_SPACE, FENCE)] and "Fence too long: 9 > 8" in texts(out)
    assert r.server.upload_peer is None
    assert acks(r.upload(fence_items(8))) == [(mav.MAV_MISSION_ACCEPTED, FENCE)]
