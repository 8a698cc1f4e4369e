"""A leaner decode of the hot messages, same results: ODOMETRY and SET_POSITION_TARGET_LOCAL_NED
(every step) and the pose streams beside them (LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT).

pymavlink's MAVLink.parse_buffer spends most of a hot frame's ~13 us in Python bookkeeping: a
parse_char per frame, slicing the buffer twice, and a per-field loop with sum()/isinstance()
for messages with arrays. `parse_buffer(mav, data)` takes whole unsigned MAVLink2 frames of the
hot ids off the front of `data` itself, with a field map worked out once per message class,
and hands everything else to pymavlink unchanged, from the first frame it does not take.

It takes a frame only when pymavlink would accept it without a decision of its own: the
parser holds no partial frame, no signing key is set on the parser (with signing every frame
goes through pymavlink, which checks the signature or asks allow_unsigned_callback), no
callback is set, CRC checks are on (MAV_IGNORE_CRC unset), the frame is MAVLink2 with no
incompat flags, whole in `data`, and its CRC (with the message's CRC extra) matches. Anything
else, a bad CRC included, goes to pymavlink, which counts and reports it as it always did.
The message objects are built as pymavlink's decode builds them (same constructor, same
_header, _msgbuf, _payload, _crc, _signed), and the parser's counters move the same way.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

HOT_IDS = (mav.MAVLINK_MSG_ID_ODOMETRY, mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
           mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE,
           mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
_V2 = mav.PROTOCOL_MARKER_V2
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id lo/hi
_CRC = struct.Struct("<H")
_crc16 = mav.mcrf4xx  # fastcrc's C CRC-16/MCRF4XX, as pymavlink's x25crc uses; None without it
_IDLE_V2 = mav.HEADER_LEN_V2 + 2


class _Layout:
    """How one message class's unpacked payload maps to its constructor arguments (pymavlink's
    decode does the same per frame: order_map, len_map, arrays as lists, strings stripped of
    their NULs); worked out once, as one generated expression over the unpacked tuple."""

    __slots__ = ("cls", "size", "unpack", "crc_extra", "values")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.size = cls.unpacker.size
        self.unpack = cls.unpacker.unpack
        self.crc_extra = bytes([cls.crc_extra])
        lengths, orders = cls.lengths, cls.orders
        fmt = cls.unpacker.format
        plain = sum(lengths) == len(lengths)  # no arrays: a reordering only
        args = []
        for order in orders:
            tip = order if plain else sum(lengths[:order])
            n = lengths[order]
            if _is_string(fmt, tip):
                args.append(f"t[{tip}].rstrip(b'\\x00')")
            elif n > 1 and not plain:
                args.append(f"list(t[{tip}:{tip + n}])")
            else:
                args.append(f"t[{tip}]")
        # the expression is built from integers only
        self.values = eval(f"lambda t: ({', '.join(args)},)")  # noqa: S307


def _is_string(fmt: str, index: int) -> bool:
    """Is item `index` of a struct format (as unpacked) a bytes string ('Ns')?"""
    items = struct.Struct(fmt).unpack(bytes(struct.calcsize(fmt)))
    return isinstance(items[index], bytes)


_LAYOUTS: dict[int, _Layout] = {i: _Layout(mav.mavlink_map[i]) for i in HOT_IDS}


def usable(parser: Any) -> bool:
    """May frames for `parser` be taken here at all (see the module's conditions)?"""
    return (_crc16 is not None and not mav.MAVLINK_IGNORE_CRC and parser.signing.secret_key is None
            and parser.callback is None and len(parser.buf) == parser.buf_index)


def parse_buffer(parser: Any, data: Any) -> list[Any] | None:
    """mav.MAVLink.parse_buffer(data) for `parser`, with the hot frames at the front of `data`
    decoded here. Same return: the messages (None when there are none)."""
    if not usable(parser):
        return _pymavlink(parser, data)
    out: list[Any] = []
    pos, n = 0, len(data)
    layouts, header, crc16 = _LAYOUTS, _HEADER, _crc16
    while n - pos >= 12:
        magic, mlen, incompat, compat, seq, src_sys, src_comp, id_lo, id_hi = \
            header.unpack_from(data, pos)
        msg_id = id_lo | (id_hi << 16)
        lay = layouts.get(msg_id)
        end = pos + 12 + mlen
        if magic != _V2 or incompat or lay is None or end > n:
            break
        frame = bytearray(data[pos:end])
        crc = _CRC.unpack_from(frame, 10 + mlen)[0]
        if crc16(lay.crc_extra, crc16(memoryview(frame)[1:10 + mlen], 0xFFFF)) != crc:
            break  # pymavlink reports it (bad CRC) and counts the error
        payload = frame[10:10 + mlen]
        size = lay.size
        if mlen < size:
            payload = payload + bytes(size - mlen)  # MAVLink2 trailing-zero truncation
        elif mlen > size:
            payload = payload[:size]
        m = lay.cls(*lay.values(lay.unpack(payload)))
        m._signed = False
        m._msgbuf = frame
        m._payload = frame[6:-2]
        m._crc = crc
        h = m._header  # the constructor's own, filled in (incompat is 0, msgId the class's)
        h.mlen = mlen
        h.seq = seq
        h.srcSystem = src_sys
        h.srcComponent = src_comp
        h.compat_flags = compat
        out.append(m)
        pos = end
    if pos:
        parser.total_bytes_received += pos
        parser.total_packets_received += len(out)
        parser.expected_length = _IDLE_V2  # where pymavlink leaves it after a MAVLink2 frame
        if pos < n:
            rest = parser.parse_buffer(data[pos:])
            if rest:
                out += rest
        return out
    return _pymavlink(parser, data)


def _pymavlink(parser: Any, data: Any) -> list[Any] | None:
    msgs: list[Any] | None = parser.parse_buffer(data)
    return msgs
