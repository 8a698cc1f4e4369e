"""Hostile input on the service's receive path (hypothesis): random bytes, mutated frames,
MAVLink 1 and 2 mixed, and valid messages with hostile fields. Nothing escapes, nothing hangs,
the mission and parameters stay as they were, and every refusal is the protocol's."""

from __future__ import annotations

import math
import random
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import SimClock
from vfo_rt.io.memlink import MemoryLink as ByteLink
from vfo_rt.io.memlink import encoder, hostile_inputs, valid_frames
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import to_mission_item_int
from vfo_rt.service.service import Service, ServiceConfig

GCS = encoder(255, 190)
FW = encoder(1, 1)
INPUTS = {"n": 0}
BATCH = 8
F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


def odom(t_ms: int) -> bytes:
    q = [1.0, 0.0, 0.0, 0.0]
    m = mav.MAVLink_odometry_message(t_ms * 1000, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD,
                                     -4.0, 3.5, 0.0, q, 0, 0, 0, 0, 0, 0, [math.nan] * 21,
                                     [math.nan] * 21, 0, 0, 0)
    return bytes(m.pack(FW))


def make_service() -> tuple[Service, ByteLink, ByteLink, SimClock]:
    clock = SimClock(100.0)
    veh, gcs = ByteLink(1, 191), ByteLink(1, 1)
    svc = Service(ServiceConfig(clock="wall", planning="inline"), veh, [gcs], clock=clock,
                  wall=clock)
    veh.inbox.append(odom(1000))
    svc.tick(clock.now(), clock.now())
    # a real upload of SimA through the protocol
    items = read_mission_file(builtin_mission("simA"))
    gcs.inbox.append(bytes(mav.MAVLink_mission_count_message(1, 1, len(items), 0).pack(GCS)))
    svc.read_links(clock.now())
    for it in items:
        gcs.inbox.append(bytes(to_mission_item_int(it, 1, 1).pack(GCS)))
        svc.read_links(clock.now())
    acks = [m for m in gcs.decode_sent() if m.get_type() == "MISSION_ACK"]
    assert acks and acks[-1].type == mav.MAV_MISSION_ACCEPTED
    return svc, veh, gcs, clock


@pytest.fixture(scope="module")
def rig():
    return make_service()


VALID = valid_frames(GCS)


@st.composite
def mutated_frame(draw) -> bytes:
    b = bytearray(draw(st.sampled_from(VALID)))
    kind = draw(st.sampled_from(["flip", "truncate", "len", "msgid", "crc", "extend"]))
    if kind == "flip":
        i = draw(st.integers(0, len(b) - 1))
        b[i] ^= draw(st.integers(1, 255))
    elif kind == "truncate":
        b = b[: draw(st.integers(0, len(b) - 1))]
    elif kind == "len":
        b[1] = draw(st.integers(0, 255))
    elif kind == "msgid":
        if b[0] == 0xFD:
            b[7], b[8], b[9] = draw(st.integers(0, 255)), draw(st.integers(0, 255)), 0
        else:
            b[5] = draw(st.integers(0, 255))
    elif kind == "crc":
        b[-1] ^= 0xFF
    else:
        b += draw(st.binary(max_size=40))
    return bytes(b)


# Valid frames with hostile fields, none of which a correct service may act on.
hostile_msg = st.one_of(
    st.builds(lambda c, t: mav.MAVLink_mission_count_message(1, 1, c, t),
              st.sampled_from([65535, 10001, 50000]), st.integers(0, 255)),
    st.builds(lambda c, t: mav.MAVLink_mission_count_message(1, 1, c, t),
              st.integers(2, 20), st.integers(3, 255)),  # unknown mission types
    st.builds(lambda s, p, x: mav.MAVLink_mission_item_int_message(
        1, 1, s, 1, 16, 0, 1, p, p, p, p, x, x, p, 0),
        st.integers(0, 65535), F32.filter(lambda v: not math.isfinite(v)),
        st.integers(-(2**31), 2**31 - 1)),
    st.builds(lambda s, c: mav.MAVLink_mission_item_int_message(
        1, 1, s, 1, c, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0), st.integers(0, 65535),
        st.sampled_from([17, 18, 19, 20, 21, 22, 31, 177, 183, 201])),
    st.builds(lambda s: mav.MAVLink_mission_set_current_message(1, 1, s), st.integers(6, 65535)),
    st.builds(lambda n, v, t: mav.MAVLink_param_set_message(1, 1, n, v, t),
              st.sampled_from([b"NO_SUCH_PARAM", b"", b"\xff\xfe", b"VFO_KP\x00X", b"A" * 16]),
              F32, st.integers(0, 255)),
    st.builds(lambda n, v: mav.MAVLink_param_set_message(1, 1, n, v, 9),
              st.sampled_from([b"VFO_KP", b"VFO_ETA", b"WP_SPEED", b"VFO_RATE_HZ", b"VFO_PROFILE"]),
              st.one_of(F32.filter(lambda v: not math.isfinite(v)), st.sampled_from(
                  [-1.0, 1e9, 0.5, 2.5, -1e-9]))),
    st.builds(lambda i: mav.MAVLink_param_request_read_message(1, 1, b"", i),
              st.integers(-32768, 32767)),
    st.builds(lambda c, p: mav.MAVLink_command_long_message(1, 1, c, 0, p, p, p, p, p, p, p),
              st.integers(0, 65535).filter(lambda c: c not in (400, 300, 176, 224, 511, 512, 520)),
              F32),
    st.builds(lambda c: mav.MAVLink_command_long_message(1, 1, c, 0, *([math.nan] * 7)),
              st.sampled_from([400, 300, 176, 224, 511, 512, 520])),
    st.builds(lambda m: mav.MAVLink_set_mode_message(1, 1, m), st.integers(0, 2**32 - 1).filter(
        lambda m: m not in (4, 10, 15))),
)


def check_unchanged(svc: Service, mission, params) -> None:
    assert svc.counters.exceptions == 0
    assert svc.missions.mission == mission
    assert svc.params.snapshot() == params
    assert not svc.armed


def feed(rig, chunks: list[bytes]) -> None:
    svc, _veh, gcs, clock = rig
    mission, params = svc.missions.mission, svc.params.snapshot()
    for k in range(0, len(chunks), BATCH):  # a tick's worth of arrivals at a time
        gcs.inbox.extend(chunks[k : k + BATCH])
        t0 = time.perf_counter()
        clock.advance(0.02)
        svc.tick(clock.now(), clock.now())
        assert time.perf_counter() - t0 < 2.0  # no hang (a bound, not a timing: 100x a tick)
    INPUTS["n"] += len(chunks)
    gcs.sent.clear()
    check_unchanged(svc, mission, params)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.one_of(st.binary(min_size=1, max_size=300), mutated_frame()), min_size=100,
                max_size=200))
def test_random_and_mutated_bytes(rig, chunks):
    feed(rig, chunks)


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.tuples(hostile_msg, st.booleans()), min_size=100, max_size=200))
def test_hostile_fields_are_refused(rig, msgs):
    feed(rig, [bytes(m.pack(GCS, force_mavlink1=v1 and m.id < 256)) for m, v1 in msgs])


@settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.integers(0, 2**32 - 1))
def test_bulk_seeded_hostile_stream(rig, seed):
    feed(rig, hostile_inputs(random.Random(seed), 10_000))


def test_at_least_1e5_inputs_ran():
    assert INPUTS["n"] >= 100_000 or INPUTS["n"] == 0  # 0: the generators above were deselected


def test_refusals_are_the_protocols():
    svc, _veh, gcs, clock = make_service()
    send = [
        mav.MAVLink_param_set_message(1, 1, b"VFO_KP", math.nan, 9),
        mav.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_mission_count_message(1, 1, 65535, 0),
        mav.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, 9),
    ]
    for m in send:
        gcs.inbox.append(bytes(m.pack(GCS)))
    svc.tick(clock.now(), clock.now())
    out = gcs.decode_sent()
    pv = [m for m in out if m.get_type() == "PARAM_VALUE" and m.param_id == "VFO_KP"]
    assert pv and pv[0].param_value == pytest.approx(5.0)  # the unchanged value
    acks = [m for m in out if m.get_type() == "COMMAND_ACK" and m.command == 31999]
    assert acks and acks[0].result == mav.MAV_RESULT_UNSUPPORTED
    macks = [m for m in out if m.get_type() == "MISSION_ACK"]
    assert macks and macks[0].type == mav.MAV_MISSION_NO_SPACE
    texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert any("VFO_KP" in t for t in texts) and any("NO_SUCH" in t for t in texts)


def test_structured_frames_with_hostile_fields_keep_the_invariants():
    """tools.fuzz --structured, seeded and short: well-formed frames (uploads included) whose
    fields come from random bytes; the service may change state, never break an invariant."""
    from tools.fuzz import invariants, structured_frames, structured_input, structured_state

    state = structured_state()
    svc = state[0]
    rnd = random.Random(7)
    frames = 0
    for _ in range(3000):
        data = rnd.randbytes(rnd.randint(1, 200))
        frames += len(structured_frames(data, state[3], state[4]))
        structured_input(state, data)  # raises AssertionError naming the input on a violation
    assert frames > 6000
    assert invariants(svc) is None
    # the check can fail: a parameter forced out of its range is caught
    svc.params._values["VFO_KP"] = -1.0
    assert "VFO_KP" in (invariants(svc) or "")
