"""MissionServer: messages go through a real pack/parse so source ids are set as on a link."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.mission_server import (
    ITEM_TIMEOUT_S,
    MAX_RETRIES,
    NO_MISSION_TOTAL,
    MissionRejected,
    MissionServer,
)
from vfo_rt.mavlink.types import Outgoing
from vfo_rt.mission.items import MissionItem, from_mavlink, to_mission_item, to_mission_item_int

VEH = (1, 1)
GCS = (255, 190)
OTHER = (254, 0)
FRAME = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
WP = mav.MAV_CMD_NAV_WAYPOINT


def wire(msg, src=GCS):
    """Pack as `src` and parse back, so get_srcSystem()/get_srcComponent() work."""
    buf = msg.pack(mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
    parsed = mav.MAVLink(None).parse_buffer(buf)
    assert parsed and len(parsed) == 1
    return parsed[0]


def items(n: int, base: float = 47.0) -> list[MissionItem]:
    return [
        MissionItem(seq=i, frame=FRAME, command=WP, x=base + i * 1e-4, y=8.0 + i * 1e-4, z=0.0)
        for i in range(n)
    ]


def wire_items(src_items: list[MissionItem], legacy: bool = False) -> list[MissionItem]:
    """What the server stores for `src_items` after the int/float encoding."""
    enc = to_mission_item if legacy else to_mission_item_int
    return [from_mavlink(wire(enc(it, *VEH))) for it in src_items]


class Harness:
    def __init__(self, reject_at: int | None = None):
        self.replaced: list[tuple[list[MissionItem], object]] = []
        self.cleared = 0
        self.reject_at = reject_at
        self.server = MissionServer(
            *VEH, self.validate, self.on_replace, self.on_clear, self.on_set_current
        )

    def validate(self, its: list[MissionItem]) -> object:
        for it in its:
            if not (math.isfinite(it.x) and math.isfinite(it.y)):
                raise MissionRejected(mav.MAV_MISSION_INVALID_PARAM5_X, "bad position", it.seq)
        if self.reject_at is not None and len(its) > self.reject_at:
            raise MissionRejected(mav.MAV_MISSION_INVALID, "coincident way-points", self.reject_at)
        return ("plan", len(its))

    def on_replace(self, its, plan):
        self.replaced.append((its, plan))

    def on_clear(self):
        self.cleared += 1

    def on_set_current(self, seq: int) -> bool:
        return seq != 0  # refuse home, for the test

    def send(self, msg, now=0.0, src=GCS) -> list[Outgoing]:
        return self.server.handle(wire(msg, src), now)


def types(out: list[Outgoing]) -> list[str]:
    return [o.msg.get_type() for o in out]


def acks(out: list[Outgoing]) -> list[int]:
    return [o.msg.type for o in out if o.msg.get_type() == "MISSION_ACK"]


def texts(out: list[Outgoing]) -> str:
    return " | ".join(o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT")


def upload(h: Harness, its: list[MissionItem], src=GCS, legacy=False, now=0.0) -> list[Outgoing]:
    """Act as a well-behaved GCS: answer each request with the requested item."""
    out = h.send(mav.MAVLink_mission_count_message(*VEH, len(its)), now, src)
    for _ in range(len(its) + 1):
        reqs = [o for o in out if o.msg.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")]
        if not reqs:
            return out
        assert reqs[0].dest == src
        seq = reqs[0].msg.seq
        enc = to_mission_item if legacy else to_mission_item_int
        out = h.send(enc(its[seq], *VEH), now, src)
    return out


def test_full_upload_int_items():
    h = Harness()
    its = items(4)
    out = upload(h, its)
    assert types(out) == ["MISSION_ACK"] and acks(out) == [mav.MAV_MISSION_ACCEPTED]
    assert out[0].dest == GCS and out[0].msg.target_system == GCS[0]
    assert h.server.mission == wire_items(its)
    assert len(h.replaced) == 1 and h.replaced[0] == (wire_items(its), ("plan", 4))
    assert h.server.current_seq == 1
    assert h.server.upload_peer is None


def test_legacy_float_items_switch_requests_to_mission_request():
    h = Harness()
    its = items(3)
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 3))
    assert types(out) == ["MISSION_REQUEST_INT"]  # first ask is always the INT form
    out = h.send(to_mission_item(its[0], *VEH))
    assert types(out) == ["MISSION_REQUEST"] and out[0].msg.seq == 1
    out = upload(h, its, legacy=True)  # restart from the same peer, all legacy
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED]
    assert h.server.mission == wire_items(its, legacy=True)


def test_mission_of_only_home_goes_to_validator():
    h = Harness()
    out = upload(h, items(1))
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED]
    assert len(h.replaced) == 1 and len(h.server.mission) == 1
    cur = h.server.mission_current_msg(0.0).msg
    assert cur.total == NO_MISSION_TOTAL and cur.mission_state == mav.MISSION_STATE_NO_MISSION


def test_download_several_requests_at_once_without_final_ack_then_upload():
    h = Harness()
    its = items(4)
    upload(h, its)
    out = h.send(mav.MAVLink_mission_request_list_message(*VEH))
    assert types(out) == ["MISSION_COUNT"] and out[0].msg.count == 4 and out[0].dest == GCS
    # MAVProxy style: several requests in flight, any order, mixed legacy; no final ACK.
    got = {}
    for seq in (2, 0, 3, 1, 2):
        (o,) = h.send(mav.MAVLink_mission_request_int_message(*VEH, seq))
        assert o.msg.get_type() == "MISSION_ITEM_INT" and o.dest == GCS
        got[seq] = o.msg
    (legacy,) = h.send(mav.MAVLink_mission_request_message(*VEH, 3))
    assert legacy.msg.get_type() == "MISSION_ITEM" and legacy.msg.seq == 3
    assert math.isclose(legacy.msg.x, its[3].x, rel_tol=1e-6)
    assert [got[s].current for s in range(4)] == [0, 1, 0, 0]
    assert [from_mavlink(wire(got[s])).x for s in range(4)] == [i.x for i in wire_items(its)]
    # Another GCS uploads right away: no download state holds it.
    new = items(3, base=46.0)
    out = upload(h, new, src=OTHER)
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED]
    assert h.server.mission == wire_items(new)
    # The late final ACK of the download is simply accepted.
    assert h.send(mav.MAVLink_mission_ack_message(*VEH, mav.MAV_MISSION_ACCEPTED)) == []


def test_download_empty_and_out_of_range():
    h = Harness()
    (o,) = h.send(mav.MAVLink_mission_request_list_message(*VEH))
    assert o.msg.count == 0
    out = h.send(mav.MAVLink_mission_request_int_message(*VEH, 0))
    assert acks(out) == [mav.MAV_MISSION_INVALID_SEQUENCE] and "no item 0" in texts(out)


def test_timeout_retries_then_cancel_keeps_old_mission():
    h = Harness()
    old = items(3)
    upload(h, old)
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 5), now=10.0)
    out = h.send(to_mission_item_int(items(5)[0], *VEH), now=10.0)
    assert out[0].msg.seq == 1
    t = 10.0
    resent = 0
    while True:
        t += ITEM_TIMEOUT_S / 5  # polls faster than the timeout resend only once per timeout
        out = h.server.poll(t)
        if acks(out):
            break
        resent += sum(o.msg.get_type() == "MISSION_REQUEST_INT" and o.msg.seq == 1 for o in out)
        assert t < 10.0 + 10 * ITEM_TIMEOUT_S * MAX_RETRIES
    assert resent == MAX_RETRIES
    assert acks(out) == [mav.MAV_MISSION_OPERATION_CANCELLED] and "timed out" in texts(out)
    assert h.server.mission == wire_items(old) and len(h.replaced) == 1
    assert h.server.poll(t + 100) == []


def test_upload_stopping_half_way_changes_nothing():
    h = Harness()
    upload(h, items(2))
    h.send(mav.MAVLink_mission_count_message(*VEH, 4), now=0.0)
    h.send(to_mission_item_int(items(4)[0], *VEH), now=0.0)
    out = h.server.poll(60.0)  # one late poll is enough to end it
    assert acks(out) == [mav.MAV_MISSION_OPERATION_CANCELLED]
    assert len(h.server.mission) == 2 and h.server.upload_peer is None


def test_cancel_by_uploader():
    h = Harness()
    upload(h, items(2))
    h.send(mav.MAVLink_mission_count_message(*VEH, 4))
    # a cancel from someone else does nothing
    h.send(mav.MAVLink_mission_ack_message(*VEH, mav.MAV_MISSION_OPERATION_CANCELLED), src=OTHER)
    assert h.server.upload_peer == GCS
    out = h.send(mav.MAVLink_mission_ack_message(*VEH, mav.MAV_MISSION_OPERATION_CANCELLED))
    assert out == [] and h.server.upload_peer is None
    assert len(h.server.mission) == 2 and h.server.poll(100.0) == []


def test_busy_refusal_for_second_peer_and_restart_from_same_peer():
    h = Harness()
    its = items(3)
    h.send(mav.MAVLink_mission_count_message(*VEH, 3))
    h.send(to_mission_item_int(its[0], *VEH))
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 2), src=OTHER)
    assert acks(out) == [mav.MAV_MISSION_DENIED] and out[0].dest == OTHER
    assert "busy" in texts(out)
    # same peer restarts: request 0 again
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 3))
    assert types(out) == ["MISSION_REQUEST_INT"] and out[0].msg.seq == 0
    assert acks(upload(h, its)) == [mav.MAV_MISSION_ACCEPTED]


def test_rejection_keeps_old_mission_and_explains():
    h = Harness(reject_at=3)
    upload(h, items(3))
    out = upload(h, items(5, base=40.0))
    assert acks(out) == [mav.MAV_MISSION_INVALID]
    assert texts(out) == "Mission rejected: item 3: coincident way-points"
    assert all(o.dest == GCS for o in out)
    assert h.server.mission == wire_items(items(3)) and len(h.replaced) == 1
    # our ACK got lost, the GCS repeats its last item: the same answer comes back
    out = h.send(to_mission_item_int(items(5, base=40.0)[4], *VEH))
    assert acks(out) == [mav.MAV_MISSION_INVALID]


def test_long_rejection_text_is_chunked():
    h = Harness()

    def validate(its):
        raise MissionRejected(mav.MAV_MISSION_INVALID, "x" * 120, 7)

    h.server._plans[mav.MAV_MISSION_TYPE_MISSION].validate = validate
    out = upload(h, items(2))
    chunks = [o.msg for o in out if o.msg.get_type() == "STATUSTEXT"]
    assert len(chunks) == 3 and all(len(c.text) <= 50 for c in chunks)
    assert len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]
    assert "".join(c.text for c in chunks).startswith("Mission rejected: item 7: xxx")


def test_clear_all_and_count_zero():
    h = Harness()
    upload(h, items(3))
    out = h.send(mav.MAVLink_mission_clear_all_message(*VEH))
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED] and h.server.mission == [] and h.cleared == 1
    upload(h, items(3))
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 0))
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED] and h.server.mission == [] and h.cleared == 2


def test_clear_refused_by_service():
    h = Harness()
    upload(h, items(3))

    def refuse():
        raise MissionRejected(mav.MAV_MISSION_DENIED, "mission running")

    h.server._plans[mav.MAV_MISSION_TYPE_MISSION].on_clear = refuse
    out = h.send(mav.MAVLink_mission_clear_all_message(*VEH))
    assert acks(out) == [mav.MAV_MISSION_DENIED] and "mission running" in texts(out)
    assert len(h.server.mission) == 3


def test_count_above_max():
    h = Harness()
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 10001))
    assert acks(out) == [mav.MAV_MISSION_NO_SPACE] and "10001" in texts(out)
    assert h.server.upload_peer is None


def test_fence_rally_and_unknown_types():
    h = Harness()
    fence = mav.MAV_MISSION_TYPE_FENCE
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 0, fence))
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED] and out[0].msg.mission_type == fence
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 3, mav.MAV_MISSION_TYPE_RALLY))
    assert acks(out) == [mav.MAV_MISSION_UNSUPPORTED] and "rally" in texts(out)
    (o,) = h.send(mav.MAVLink_mission_request_list_message(*VEH, fence))
    assert o.msg.count == 0 and o.msg.mission_type == fence
    out = h.send(mav.MAVLink_mission_count_message(*VEH, 3, 7))
    assert acks(out) == [mav.MAV_MISSION_UNSUPPORTED]
    assert h.server.upload_peer is None


def test_out_of_order_and_duplicate_items():
    h = Harness()
    its = items(4)
    h.send(mav.MAVLink_mission_count_message(*VEH, 4))
    (o,) = h.send(to_mission_item_int(its[0], *VEH))
    assert o.msg.seq == 1
    (o,) = h.send(to_mission_item_int(its[3], *VEH))  # out of sequence: ask 1 again
    assert o.msg.seq == 1
    assert h.send(to_mission_item_int(its[0], *VEH)) == []  # duplicate of previous: ignored
    fence_item = to_mission_item_int(its[1], *VEH)
    fence_item.mission_type = mav.MAV_MISSION_TYPE_FENCE
    assert h.send(fence_item) == []  # wrong plan type: ignored
    for seq in (1, 2):
        h.send(to_mission_item_int(its[seq], *VEH))
    out = h.send(to_mission_item_int(its[3], *VEH))
    assert acks(out) == [mav.MAV_MISSION_ACCEPTED]
    assert h.server.mission == wire_items(its)


def test_not_for_us_is_ignored():
    h = Harness()
    assert h.send(mav.MAVLink_mission_count_message(2, 1, 3)) == []
    assert h.send(mav.MAVLink_mission_count_message(1, 5, 3)) == []
    assert h.send(mav.MAVLink_mission_count_message(0, 0, 3)) == []  # no broadcast writes
    (o,) = h.send(mav.MAVLink_mission_request_list_message(0, 0))  # broadcast read is fine
    assert o.msg.get_type() == "MISSION_COUNT"


def test_stray_item_without_upload():
    h = Harness()
    out = h.send(to_mission_item_int(items(1)[0], *VEH))
    assert acks(out) == [mav.MAV_MISSION_ERROR] and h.server.mission == []


def test_set_current():
    h = Harness()
    upload(h, items(4))
    out = h.send(mav.MAVLink_mission_set_current_message(*VEH, 2))
    assert types(out) == ["MISSION_CURRENT"] and out[0].dest is None
    assert out[0].msg.seq == 2 and out[0].msg.total == 3 and h.server.current_seq == 2
    out = h.send(mav.MAVLink_mission_set_current_message(*VEH, 9))
    assert types(out) == ["STATUSTEXT", "MISSION_CURRENT"] and out[1].msg.seq == 2
    out = h.send(mav.MAVLink_mission_set_current_message(*VEH, 0))  # service refuses
    assert "refused" in texts(out) and h.server.current_seq == 2
    (o,) = h.server.set_current(3)
    assert o.msg.seq == 3 and h.server.current_seq == 3
    (item,) = h.send(mav.MAVLink_mission_request_int_message(*VEH, 3))
    assert item.msg.current == 1
    with pytest.raises(ValueError):
        h.server.set_current(4)


# ---- property: random protocol traffic ---------------------------------------------------

finite = st.floats(-90, 90)
finite_or_not = st.one_of(finite, finite, finite, st.sampled_from([math.nan, math.inf, -math.inf]))
peer = st.sampled_from([GCS, OTHER])
mtype = st.sampled_from([0, 0, 0, 1, 2, 255])
message = st.one_of(
    st.tuples(st.just("count"), peer, st.integers(0, 4), mtype),
    st.tuples(st.just("item"), peer, st.integers(0, 7), finite_or_not, st.booleans(), mtype),
    st.tuples(st.just("req"), peer, st.integers(0, 7), st.booleans()),
    st.tuples(st.just("list"), peer, mtype),
    st.tuples(st.just("ack"), peer, st.sampled_from([0, 1, mav.MAV_MISSION_OPERATION_CANCELLED])),
    st.tuples(st.just("clear"), peer, mtype),
    st.tuples(st.just("setcur"), peer, st.integers(0, 7)),
    st.tuples(st.just("poll"), st.floats(0, 0.4)),
)
# A peer answering the last request it got, so complete uploads happen among the noise.
answer = st.tuples(st.just("answer"), peer, finite_or_not, st.booleans())
traffic = st.tuples(st.integers(0, 2), message, answer).map(lambda t: t[2] if t[0] else t[1])


def build(m):
    kind = m[0]
    if kind == "count":
        return mav.MAVLink_mission_count_message(*VEH, m[2], m[3])
    if kind == "item":
        it = MissionItem(seq=m[2], frame=FRAME, command=WP, x=m[3], y=8.0, mission_type=m[5])
        return (to_mission_item if m[4] else to_mission_item_int)(it, *VEH)
    if kind == "req":
        cls = (
            mav.MAVLink_mission_request_message if m[3] else mav.MAVLink_mission_request_int_message
        )
        return cls(*VEH, m[2])
    if kind == "list":
        return mav.MAVLink_mission_request_list_message(*VEH, m[2])
    if kind == "ack":
        return mav.MAVLink_mission_ack_message(*VEH, m[2])
    if kind == "clear":
        return mav.MAVLink_mission_clear_all_message(*VEH, m[2])
    return mav.MAVLink_mission_set_current_message(*VEH, m[2])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(traffic, max_size=40))
def test_random_traffic_never_raises_and_mission_is_old_or_a_complete_upload(msgs):
    h = Harness()
    expected = wire_items(items(2))
    h.server.restore(expected)
    since_count: dict[tuple, list[MissionItem]] = {GCS: [], OTHER: []}
    count_of: dict[tuple, int] = {}
    last_request: dict[tuple, int] = {}
    now = 0.0
    for m in msgs:
        n_replaced = len(h.replaced)
        if m[0] == "answer":
            if m[1] not in last_request:
                continue
            m = ("item", m[1], last_request[m[1]], m[2], m[3], 0)
        if m[0] == "poll":
            now += m[1]
            out = h.server.poll(now)
        else:
            src, msg = m[1], build(m)
            if m[0] == "count" and m[3] == 0:  # other plan types leave a mission upload alone
                since_count[src], count_of[src] = [], m[2]
            out = h.send(msg, now, src)
            if m[0] == "item":
                since_count[src].append(from_mavlink(wire(msg, src)))
        for o in out:
            assert o.dest in (None, GCS, OTHER)
            if o.msg.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                last_request[o.dest] = o.msg.seq
            o.msg.pack(mav.MAVLink(None, *VEH))  # every output must be packable
        accepted = [
            o
            for o in out
            if o.msg.get_type() == "MISSION_ACK" and o.msg.type == mav.MAV_MISSION_ACCEPTED
        ]
        if len(h.replaced) > n_replaced:
            # a complete upload, in order, of items its peer sent since its MISSION_COUNT
            (ack,) = accepted
            its, plan = h.replaced[-1]
            peer = ack.dest
            assert len(its) == count_of[peer] and plan == ("plan", len(its))
            assert [i.seq for i in its] == list(range(len(its)))
            assert all(i in since_count[peer] for i in its)
            expected = its
        elif m[0] in ("count", "clear") and any(a.msg.mission_type in (0, 255) for a in accepted):
            expected = []  # MISSION_COUNT 0 or MISSION_CLEAR_ALL
        assert h.server.mission == expected
