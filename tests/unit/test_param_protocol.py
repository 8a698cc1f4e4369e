"""ParamStore and ParamServer; messages go through a real pack/parse like on a link."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.param_server import FTP_HEADER, ParamServer, ftp_refusal
from vfo_rt.mavlink.params import INT8, INT32, PARAM_DEFS, REAL32, ParamDef, ParamStore

VEH = (1, 1)
GCS = (255, 190)


def wire(msg, src=GCS):
    """Pack as `src` and parse back, so get_srcSystem()/get_srcComponent() work."""
    buf = msg.pack(mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
    parsed = mav.MAVLink(None).parse_buffer(buf)
    assert parsed and len(parsed) == 1
    return parsed[0]


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.fixture
def server() -> ParamServer:
    return ParamServer(ParamStore(), *VEH)


def send(server: ParamServer, msg, src=GCS):
    return server.handle(wire(msg, src), 0.0)


def param_set(name: str, value: float, ptype=REAL32):
    return mav.MAVLink_param_set_message(*VEH, name.encode(), value, ptype)


def texts(out) -> str:
    return " | ".join(o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT")


# ---- store ---------------------------------------------------------------------------------


def test_table_defaults_and_names():
    store = ParamStore()
    assert store.get("VFO_K1") == 10.0 and store.get("VFO_RATE_HZ") == 50
    assert isinstance(store.get("VFO_PROFILE"), int)
    assert all(len(n) <= 16 for n in store.names())
    assert store.names() == [d.name for d in PARAM_DEFS]
    assert store.snapshot()["WP_SPEED"] == 0.4


def test_set_checks_range_type_finite_and_eta_below_kp():
    store = ParamStore()
    assert store.set("VFO_K1", 20.0) == (True, "")
    assert not store.set("VFO_K1", 500.0)[0]
    assert not store.set("VFO_K1", math.nan)[0]
    assert not store.set("VFO_K1", math.inf)[0]
    assert store.set("VFO_PROFILE", 0.0) == (True, "") and store.get("VFO_PROFILE") == 0
    ok, why = store.set("VFO_PROFILE", 0.5)
    assert not ok and "integer" in why
    ok, why = store.set("VFO_ETA", 5.0)  # eta == kp
    assert not ok and "VFO_KP" in why and store.get("VFO_ETA") == 3.5
    ok, why = store.set("VFO_KP", 3.0)  # kp below eta, the other way round
    assert not ok and store.get("VFO_KP") == 5.0
    assert store.set("VFO_KP", 4.0)[0] and store.get("VFO_KP") == 4.0
    assert store.set("NOPE", 1.0) == (False, "unknown parameter NOPE")
    assert not store.set("VFO_K1", True)[0]


def test_float32_bounds_are_inclusive():
    store = ParamStore()
    assert store.set("VFO_K1", f32(0.01))[0]  # a GCS setting the minimum sends float32(0.01)
    assert store.set("VFO_YAW_TOL", f32(0.5))[0]
    assert not store.set("VFO_K1", 1e300)[0]


def test_listeners_fire_on_change_only():
    store = ParamStore()
    seen = []
    store.add_listener(lambda n, v: seen.append((n, v)))
    store.set("VFO_KP", 6.0)
    store.set("VFO_KP", 6.0)
    store.set("VFO_KP", 1000.0)
    assert seen == [("VFO_KP", 6.0)]


def test_load_ignores_unknown_and_bad_and_checks_pairs_together():
    store = ParamStore()
    seen = []
    store.add_listener(lambda n, v: seen.append(n))
    problems = store.load(
        {"VFO_KP": 2.0, "VFO_ETA": 1.5, "XYZ": 1, "WP_SPEED": 99.0, "VFO_RATE_HZ": 20}
    )
    # kp=2 alone would break eta=3.5 < kp, but together with eta=1.5 it is fine
    assert store.get("VFO_KP") == 2.0 and store.get("VFO_ETA") == 1.5
    assert store.get("VFO_RATE_HZ") == 20 and store.get("WP_SPEED") == 0.4
    assert len(problems) == 2 and any("XYZ" in p for p in problems)
    assert sorted(seen) == ["VFO_ETA", "VFO_KP", "VFO_RATE_HZ"]
    problems = store.load({"VFO_ETA": 50.0})  # would break the cross-check: reverted
    assert store.get("VFO_ETA") == 1.5 and problems and "VFO_KP" in problems[0]


def test_table_is_extensible():
    extra = ParamDef("X_TEST", INT32, 3, 0, 9, "", "test")
    store = ParamStore((*PARAM_DEFS, extra))
    assert store.get("X_TEST") == 3 and store.index_of("X_TEST") == len(PARAM_DEFS)
    with pytest.raises(ValueError):
        ParamStore((ParamDef("BAD", INT8, 500, 0, 1000),))  # 500 doesn't fit INT8


# ---- protocol ------------------------------------------------------------------------------


def test_request_list_sends_all_in_index_order(server):
    out = send(server, mav.MAVLink_param_request_list_message(*VEH))
    assert [o.msg.param_index for o in out] == list(range(len(PARAM_DEFS)))
    assert all(o.msg.param_count == len(PARAM_DEFS) and o.dest == GCS for o in out)
    assert [o.msg.param_id for o in out] == [d.name for d in PARAM_DEFS]
    assert server.poll(1.0) == []
    # broadcast target is a read: answered too
    assert len(send(server, mav.MAVLink_param_request_list_message(0, 0))) == len(PARAM_DEFS)
    assert send(server, mav.MAVLink_param_request_list_message(7, 0)) == []


def test_paced_list_through_poll():
    server = ParamServer(ParamStore(), *VEH, burst=5)
    out = send(server, mav.MAVLink_param_request_list_message(*VEH))
    while batch := server.poll(0.0):
        out += batch
    assert [o.msg.param_index for o in out] == list(range(len(PARAM_DEFS)))


def test_read_by_name_and_index(server):
    (o,) = send(server, mav.MAVLink_param_request_read_message(*VEH, b"WP_RADIUS", -1))
    assert o.msg.param_id == "WP_RADIUS" and o.msg.param_value == pytest.approx(0.1)
    assert o.msg.param_index == [d.name for d in PARAM_DEFS].index("WP_RADIUS")
    (o,) = send(server, mav.MAVLink_param_request_read_message(*VEH, b"", 0))
    assert o.msg.param_id == PARAM_DEFS[0].name
    assert send(server, mav.MAVLink_param_request_read_message(*VEH, b"NOPE", -1)) == []
    assert send(server, mav.MAVLink_param_request_read_message(*VEH, b"", 999)) == []


def test_16_char_name_round_trips():
    server = ParamServer(
        ParamStore((*PARAM_DEFS, ParamDef("ABCDEFGHIJKLMNOP", REAL32, 1.0, 0, 2))), *VEH
    )
    (o,) = send(server, param_set("ABCDEFGHIJKLMNOP", 1.5))
    assert wire(o.msg, VEH).param_id == "ABCDEFGHIJKLMNOP" and o.msg.param_value == 1.5


def test_int_encoding_is_ardupilot_style(server):
    (o,) = send(server, mav.MAVLink_param_request_read_message(*VEH, b"VFO_RATE_HZ", -1))
    m = wire(o.msg, VEH)
    assert m.param_type == INT32 and m.param_value == 50.0  # a cast, not bit-reinterpretation
    (o,) = send(server, mav.MAVLink_param_request_read_message(*VEH, b"VFO_PROFILE", -1))
    assert o.msg.param_type == INT8 and o.msg.param_value == 1.0
    (o,) = send(server, mav.MAVLink_param_request_read_message(*VEH, b"VFO_KP", -1))
    assert o.msg.param_type == REAL32


def test_set_ok_is_broadcast(server):
    (o,) = send(server, param_set("WP_SPEED", 0.8))
    assert o.dest is None and o.msg.param_id == "WP_SPEED"
    assert o.msg.param_value == pytest.approx(0.8) and server.store.get("WP_SPEED") == f32(0.8)
    out = send(server, param_set("VFO_RATE_HZ", 100.0, INT32))
    assert out[0].msg.param_value == 100.0 and "restart" in texts(out)
    # MAVProxy may send REAL32 for an int parameter: the value decides, as on ArduPilot
    (o,) = send(server, param_set("FS_GCS_ENABLE", 1.0, REAL32))
    assert server.store.get("FS_GCS_ENABLE") == 1 and o.msg.param_type == INT8


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("VFO_K1", 1000.0, "outside"),
        ("VFO_K1", math.nan, "finite"),
        ("VFO_PROFILE", 0.5, "integer"),
        ("VFO_ETA", 6.0, "VFO_KP"),
        ("VFO_KP", 1.0, "VFO_KP"),
    ],
)
def test_set_refused_answers_unchanged_value_and_says_why(server, name, value, why):
    before = server.store.get(name)
    out = send(server, param_set(name, value))
    assert out[0].msg.get_type() == "PARAM_VALUE" and out[0].dest == GCS
    assert out[0].msg.param_value == pytest.approx(before) and server.store.get(name) == before
    assert why in texts(out) and name in texts(out)


def test_bitwise_int_from_px4_style_gcs_is_refused(server):
    bitwise = struct.unpack("<f", struct.pack("<i", 100))[0]
    out = send(server, param_set("VFO_RATE_HZ", bitwise, INT32))
    assert server.store.get("VFO_RATE_HZ") == 50 and "integer" in texts(out)


def test_set_unknown_gives_statustext_only(server):
    out = send(server, param_set("NOPE", 1.0))
    assert [o.msg.get_type() for o in out] == ["STATUSTEXT"] and "NOPE" in texts(out)


def test_set_not_for_us_is_ignored(server):
    assert send(server, mav.MAVLink_param_set_message(2, 1, b"VFO_K1", 3.0, REAL32)) == []
    assert send(server, mav.MAVLink_param_set_message(0, 0, b"VFO_K1", 3.0, REAL32)) == []
    assert server.store.get("VFO_K1") == 10.0


def _ftp(opcode: int, seq: int = 41, session: int = 0, path: bytes = b"@PARAM/param.pck"):
    payload = FTP_HEADER.pack(seq, session, opcode, len(path), 0, 0, 0, 0) + path
    return mav.MAVLink_file_transfer_protocol_message(0, *VEH, list(payload.ljust(251, b"\0")))


def _parse_ftp(msg):
    raw = bytes(msg.payload)
    return FTP_HEADER.unpack_from(raw), raw[FTP_HEADER.size :]


def test_ftp_open_is_nacked_file_not_found(server):
    (o,) = send(server, _ftp(4))
    m = wire(o.msg, VEH)  # decodes with pymavlink
    assert m.get_type() == "FILE_TRANSFER_PROTOCOL" and (m.target_system, m.target_component) == GCS
    (seq, session, opcode, size, req_opcode, burst, _pad, _off), data = _parse_ftp(m)
    assert (seq, opcode, size, req_opcode, burst) == (42, 129, 1, 4, 0)
    assert data[0] == 10  # FileNotFound


def test_ftp_other_commands(server):
    (o,) = send(server, _ftp(15))  # BurstReadFile: UnknownCommand
    (hdr, data) = _parse_ftp(o.msg)
    assert hdr[2] == 129 and data[0] == 7
    (o,) = send(server, _ftp(2))  # ResetSessions: trivially ACKed
    assert _parse_ftp(o.msg)[0][2] == 128
    assert ftp_refusal(wire(_ftp(129))) == []  # a NAK is not a request
    assert send(server, mav.MAVLink_file_transfer_protocol_message(0, 9, 1, [0] * 251)) == []
