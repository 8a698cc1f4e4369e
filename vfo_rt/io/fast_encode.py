"""A leaner encode of the hot messages (fast_decode.HOT_IDS: ODOMETRY, the setpoint, the pose
streams), same bytes.

pymavlink's MAVLink.send(msg) packs through MAVLink_message._pack: a header object, a
byte-by-byte loop stripping trailing zeros, two CRC objects, several bytearray copies.
`send(mav, msg)` does the same work for the hot messages in fewer steps and returns True, or
returns False and does nothing, leaving the message to mav.send, whenever pymavlink would do
more: signing on (mav.signing.sign_outgoing), a send callback set, another message type.
The frame is byte for byte pymavlink's (same payload packer, MAVLink2 trailing-zero
truncation, header, CRC with CRC extra), the message gets the same _header, _payload,
_msgbuf and _crc, and mav's seq and counters move as mav.send moves them.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.fast_decode import HOT_IDS

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_crc16 = mav.mcrf4xx


class _Packer:
    __slots__ = ("msg_id", "payload", "crc_extra")

    def __init__(self, cls: Any) -> None:
        self.msg_id = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        fmt = cls.unpacker.format
        if "s" in fmt:
            raise ValueError(f"{cls.__name__}: strings are not handled here")
        # an array field as its first n items: what pymavlink's pack takes, item by item
        args = [f"*m.{name}[:{n}]" if n else f"m.{name}"
                for name, n in zip(cls.ordered_fieldnames, cls.array_lengths)]
        # the expression is built from the class's own field names
        self.payload = eval(f"lambda m, pack=pack: pack({', '.join(args)})",  # noqa: S307
                            {"pack": cls.unpacker.pack})


_PACKERS: dict[type, _Packer] = {mav.mavlink_map[i]: _Packer(mav.mavlink_map[i])
                                 for i in HOT_IDS}


def send(parser: Any, msg: Any) -> bool:
    """parser.send(msg) for a hot message (True), or False when pymavlink must do it."""
    pk = _PACKERS.get(type(msg))
    if pk is None or _crc16 is None or parser.signing.sign_outgoing \
            or parser.send_callback is not None:
        return False
    try:
        payload = pk.payload(msg)
    except (struct.error, TypeError):  # e.g. an array too short: pymavlink says it its way
        return False
    stripped = payload.rstrip(b"\x00") or payload[:1]  # MAVLink2 keeps at least one byte
    mlen, seq = len(stripped), parser.seq
    msg_id = pk.msg_id
    buf = bytearray(_HEADER.pack(253, mlen, 0, 0, seq, parser.srcSystem, parser.srcComponent,
                                 msg_id & 0xFFFF, msg_id >> 16))
    buf += stripped
    crc = _crc16(pk.crc_extra, _crc16(memoryview(buf)[1:], 0xFFFF))
    buf += _CRC.pack(crc)
    msg._payload = stripped
    h = msg._header  # refilled, not rebuilt: what pymavlink's pack would leave in a new one
    h.msgId = msg_id
    h.incompat_flags = h.compat_flags = 0
    h.mlen = mlen
    h.seq = seq
    h.srcSystem = parser.srcSystem
    h.srcComponent = parser.srcComponent
    msg._msgbuf = buf
    msg._crc = crc
    frame = bytes(buf)
    parser.file.write(frame)
    parser.seq = (seq + 1) % 256
    parser.total_packets_sent += 1
    parser.total_bytes_sent += len(frame)
    return True
