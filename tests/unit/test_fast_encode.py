"""vfo_rt.io.fast_encode writes what pymavlink's MAVLink.send writes, byte for byte, and leaves
the message and the encoder in the same state."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_fast_decode import KEY, POSE, _odometry, _setpoint
from vfo_rt.io import fast_encode
from vfo_rt.mavlink import signing


class Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, b: bytes) -> None:
        self.frames.append(bytes(b))


def _pair(rng: random.Random) -> tuple[mav.MAVLink, mav.MAVLink]:
    sysid, compid, seq = rng.randrange(256), rng.randrange(256), rng.randrange(256)
    out = []
    for _ in range(2):
        e = mav.MAVLink(Sink(), sysid, compid)
        e.seq = seq
        out.append(e)
    return out[0], out[1]


def _state(e: mav.MAVLink) -> tuple:
    return e.seq, e.total_packets_sent, e.total_bytes_sent, e.file.frames


def _msg_state(m: mav.MAVLink_message) -> tuple:
    h = m._header
    return (bytes(m._payload), bytes(m._msgbuf), m._crc,
            (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem,
             h.srcComponent))


@pytest.mark.parametrize("seed", range(5))
def test_same_frames_as_pymavlink(seed: int) -> None:
    rng = random.Random(seed)
    ref, fast = _pair(rng)
    for _ in range(300):
        make = rng.choice((_odometry, _setpoint, *POSE))
        s = rng.getstate()
        a = make(rng)
        rng.setstate(s)
        b = make(rng)
        ref.send(a)
        assert fast_encode.send(fast, b)
        assert _msg_state(a) == _msg_state(b)
    assert _state(ref) == _state(fast)
    decoded = mav.MAVLink(None)
    assert all(decoded.parse_buffer(f) for f in fast.file.frames)  # CRCs good


def test_an_all_zero_payload_keeps_one_byte() -> None:
    zero = mav.MAVLink_set_position_target_local_ned_message(0, 0, 0, 0, 0, *[0.0] * 11)
    ref, fast = _pair(random.Random(1))
    ref.send(zero)
    zero2 = mav.MAVLink_set_position_target_local_ned_message(0, 0, 0, 0, 0, *[0.0] * 11)
    assert fast_encode.send(fast, zero2)
    assert _state(ref) == _state(fast) and len(fast.file.frames[0]) == 13


def test_signing_callbacks_and_other_messages_are_left_to_pymavlink() -> None:
    rng = random.Random(2)
    _ref, fast = _pair(rng)
    fast.signing = signing.make_signing(KEY, 0)
    assert not fast_encode.send(fast, _odometry(rng))
    _ref, fast = _pair(rng)
    fast.set_send_callback(lambda m: None)
    assert not fast_encode.send(fast, _setpoint(rng))
    assert not fast_encode.send(fast, mav.MAVLink_heartbeat_message(10, 3, 0, 4, 0, 3))
    assert fast.file.frames == [] and fast.total_packets_sent == 0


def test_arrays_of_the_wrong_length_go_as_pymavlink_takes_them() -> None:
    """pymavlink packs an array's first n items: a longer list gives the same frame; a shorter
    one is left to pymavlink (which raises), with nothing written or counted here."""
    rng = random.Random(3)
    ref, fast = _pair(rng)
    m = _odometry(rng)
    long_a, long_b = _odometry(random.Random(4)), _odometry(random.Random(4))
    for msg in (long_a, long_b):
        msg.pose_covariance = msg.pose_covariance + [1.0, 2.0]
    ref.send(long_a)
    assert fast_encode.send(fast, long_b)
    assert _state(ref) == _state(fast)
    m.q = m.q[:3]
    assert not fast_encode.send(fast, m)
    assert _state(ref) == _state(fast)
    with pytest.raises(IndexError):
        ref.send(m)
