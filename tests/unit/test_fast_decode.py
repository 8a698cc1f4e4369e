"""vfo_rt.io.fast_decode gives what pymavlink's parse_buffer gives, frame for frame.

Each case feeds the same chunks to two parsers, one through pymavlink alone and one through
fast_decode.parse_buffer, and compares every message (type, every field, header, the frame
bytes, payload, CRC, signed flag) and the parsers' counters and signing state."""

from __future__ import annotations

import math
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io import fast_decode
from vfo_rt.io.link import MAVLink
from vfo_rt.mavlink import signing

KEY = bytes(range(32))


def _parser(key: bytes | None = None) -> MAVLink:
    p = MAVLink(None, 1, 191)
    p.robust_parsing = True
    if key is not None:
        p.signing = signing.make_signing(key, 0)
    return p


def _rand_float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.05:
        return math.nan
    if r < 0.08:
        return rng.choice((math.inf, -math.inf))
    if r < 0.2:
        return 0.0
    return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0]


def _odometry(rng: random.Random) -> mav.MAVLink_odometry_message:
    f = lambda: _rand_float(rng)  # noqa: E731
    return mav.MAVLink_odometry_message(
        rng.randrange(2**64), rng.randrange(256), rng.randrange(256), f(), f(), f(),
        [f() for _ in range(4)], f(), f(), f(), f(), f(), f(),
        [f() for _ in range(21)], [f() for _ in range(21)], rng.randrange(256),
        rng.randrange(256), rng.randrange(-128, 128))


def _setpoint(rng: random.Random) -> mav.MAVLink_set_position_target_local_ned_message:
    f = lambda: _rand_float(rng)  # noqa: E731
    return mav.MAVLink_set_position_target_local_ned_message(
        rng.randrange(2**32), rng.randrange(256), rng.randrange(256), rng.randrange(256),
        rng.randrange(2**16), *[f() for _ in range(11)])


def _local_position(rng: random.Random) -> mav.MAVLink_local_position_ned_message:
    return mav.MAVLink_local_position_ned_message(rng.randrange(2**32),
                                                  *[_rand_float(rng) for _ in range(6)])


def _attitude(rng: random.Random) -> mav.MAVLink_attitude_message:
    return mav.MAVLink_attitude_message(rng.randrange(2**32),
                                        *[_rand_float(rng) for _ in range(6)])


def _global_position(rng: random.Random) -> mav.MAVLink_global_position_int_message:
    i32 = lambda: rng.choice((0, rng.randrange(-2**31, 2**31)))  # noqa: E731
    i16 = lambda: rng.choice((0, rng.randrange(-2**15, 2**15)))  # noqa: E731
    return mav.MAVLink_global_position_int_message(
        rng.randrange(2**32), i32(), i32(), i32(), i32(), i16(), i16(), i16(),
        rng.choice((0, 65535, rng.randrange(2**16))))


POSE = (_local_position, _attitude, _global_position)


def _frames(rng: random.Random, n: int, sign_key: bytes | None = None) -> bytes:
    """n frames, mostly hot ones, some others, from random senders."""
    tx = mav.MAVLink(None, rng.randrange(1, 256), rng.randrange(256))
    if sign_key is not None:
        tx.signing = signing.make_signing(sign_key, 3)
    out = bytearray()
    for _ in range(n):
        tx.srcSystem, tx.srcComponent = rng.randrange(1, 256), rng.randrange(256)
        kind = rng.random()
        if kind < 0.35:
            m = _odometry(rng)
        elif kind < 0.6:
            m = _setpoint(rng)
        elif kind < 0.9:
            m = rng.choice(POSE)(rng)
        else:
            m = mav.MAVLink_heartbeat_message(10, 3, 0, 4, 0, 3)
        out += m.pack(tx)
        tx.seq = (tx.seq + 1) % 256
    return bytes(out)


def _view(m: mav.MAVLink_message) -> tuple:
    h = m.get_header()
    return (type(m).__name__, repr(m.to_dict()), bytes(m.get_msgbuf()),
            bytes(getattr(m, "_payload", None) or b""), getattr(m, "_crc", None), m.get_signed(),
            getattr(m, "_link_id", None), (h.msgId, h.incompat_flags, h.compat_flags, h.mlen,
                                           h.seq, h.srcSystem, h.srcComponent),
            _attrs(m), type(h), _attrs(h))


def _attrs(obj: object) -> str:
    """Every attribute in the order it was set (NaN-safe: compared as text), the types too."""
    return repr([(k, type(v).__name__, v) for k, v in vars(obj).items() if k != "_header"])


def _state(p: MAVLink) -> tuple:
    s = p.signing
    return (p.total_bytes_received, p.total_packets_received, p.total_receive_errors,
            bytes(p.buf[p.buf_index:]), p.expected_length, s.sig_count, s.goodsig_count,
            s.badsig_count, s.unsigned_count, s.reject_count, dict(s.stream_timestamps))


def _compare(chunks: list[bytes], key: bytes | None = None) -> list[tuple]:
    ref, fast = _parser(key), _parser(key)
    got = []
    for c in chunks:
        a = ref.parse_buffer(c) or []
        b = fast_decode.parse_buffer(fast, memoryview(c)) or []
        assert [_view(m) for m in a] == [_view(m) for m in b]
        assert _state(ref) == _state(fast)
        got += [_view(m) for m in b]
    return got


@pytest.mark.parametrize("seed", range(5))
def test_random_frames_whole_chunks(seed: int) -> None:
    rng = random.Random(seed)
    got = _compare([_frames(rng, rng.randrange(1, 6)) for _ in range(60)])
    assert {g[0] for g in got} >= {"MAVLink_odometry_message",
                                   "MAVLink_set_position_target_local_ned_message",
                                   "MAVLink_local_position_ned_message",
                                   "MAVLink_attitude_message",
                                   "MAVLink_global_position_int_message"}


@pytest.mark.parametrize("seed", range(5))
def test_frames_split_at_random_points(seed: int) -> None:
    rng = random.Random(100 + seed)
    data = _frames(rng, 80)
    cuts = sorted(rng.sample(range(1, len(data)), 40))
    chunks = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)])]
    assert len(_compare(chunks)) == 80


def test_truncated_frame_then_the_rest() -> None:
    frame = _frames(random.Random(7), 1)
    for cut in (1, 5, 11, len(frame) - 1):
        _compare([frame[:cut], frame[cut:], frame])


def test_bad_crc_is_pymavlinks_bad_data() -> None:
    rng = random.Random(8)
    data = bytearray(_frames(rng, 3))
    data[len(data) // 2] ^= 0x55  # somewhere in the second frame, most likely
    got = _compare([bytes(data), _frames(rng, 2)])
    assert any(g[0] == "MAVLink_bad_data" for g in got)


@pytest.mark.parametrize("seed", range(3))
def test_every_single_bit_flip_of_a_frame(seed: int) -> None:
    frame = bytearray(_frames(random.Random(200 + seed), 1))
    for i in range(len(frame)):
        bad = bytearray(frame)
        bad[i] ^= 1 << (i % 8)
        _compare([bytes(bad), bytes(frame)])


def test_garbage_between_frames() -> None:
    rng = random.Random(9)
    _compare([b"\x00\x01garbage" + _frames(rng, 2), _frames(rng, 2) + b"\xfd\x03", b"xyz"])


def test_signed_frames_on_a_parser_without_a_key() -> None:
    got = _compare([_frames(random.Random(10), 4, sign_key=KEY) for _ in range(5)])
    assert all(g[5] is False for g in got)  # not verified, as pymavlink leaves them


def test_signed_and_unsigned_frames_with_signing_on() -> None:
    rng = random.Random(11)
    chunks = [_frames(rng, 3, sign_key=KEY), _frames(rng, 2),
              _frames(rng, 2, sign_key=bytes(32)), _frames(rng, 3, sign_key=KEY)]
    got = _compare(chunks, key=KEY)
    assert any(g[5] is True for g in got)  # good signatures were checked and accepted
    assert any(g[0] == "MAVLink_bad_data" for g in got)  # the wrong key's were refused


def test_mavlink1_frames() -> None:
    rng = random.Random(12)
    tx = mav.MAVLink(None, 1, 1)
    v1 = _setpoint(rng).pack(tx, force_mavlink1=True) + _odometry(rng).pack(tx)
    _compare([bytes(v1), _frames(rng, 2)])


def test_a_callback_on_the_parser_still_hears_each_message() -> None:
    frames = _frames(random.Random(13), 5)
    heard: list[tuple] = []
    p = _parser()
    p.set_callback(lambda m: heard.append(_view(m)))
    out = fast_decode.parse_buffer(p, frames) or []
    assert heard == [_view(m) for m in out] and len(out) == 5


def test_hot_frames_do_not_reach_pymavlinks_parser() -> None:
    rng = random.Random(14)
    tx = mav.MAVLink(None, 1, 1)
    data = bytearray(_odometry(rng).pack(tx) + _setpoint(rng).pack(tx))
    for make in POSE:
        data += make(rng).pack(tx)
    p = _parser()
    p.parse_buffer = lambda d: pytest.fail("fell back to pymavlink")  # type: ignore[method-assign]
    out = fast_decode.parse_buffer(p, bytes(data)) or []
    assert [m.get_msgId() for m in out] == [331, 84, 32, 30, 33]
