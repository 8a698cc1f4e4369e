"""An in-memory Link: bytes in through the real MAVLink parser, bytes out. For tests and the
fuzz campaign, which drive a Service without sockets."""

from __future__ import annotations

import math
import random
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.links import Link


class MemoryLink(Link):
    def __init__(self, source_system: int = 1, source_component: int = 1) -> None:
        super().__init__("memory:", source_system, source_component)
        self.inbox: list[bytes] = []
        self.sent: list[bytes] = []
        self.connected = True

    def fileno(self) -> int | None:
        return None

    def _poll(self, now_s: float, max_bytes: int, out: list) -> None:
        while self.inbox:
            self._feed(self.mav, self.inbox.pop(0), None, out)

    def _write(self, data: bytes, to: Any = None) -> bool:
        self.sent.append(bytes(data))
        return True

    def _close_transport(self) -> None:
        pass

    def decode_sent(self) -> list[Any]:
        p = mav.MAVLink(None)
        p.robust_parsing = True
        out = []
        for b in self.sent:
            out += [m for m in (p.parse_buffer(b) or []) if m.get_type() != "BAD_DATA"]
        self.sent.clear()
        return out


def encoder(sysid: int, compid: int) -> mav.MAVLink:
    return mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def valid_frames(enc: mav.MAVLink) -> list[bytes]:
    msgs = [
        mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 0, 3),
        mav.MAVLink_param_request_list_message(1, 1),
        mav.MAVLink_mission_request_list_message(1, 1, 0),
        mav.MAVLink_param_set_message(1, 1, b"VFO_KP", 5.0, 9),
        mav.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_mission_count_message(1, 1, 3, 0),
    ]
    return [bytes(m.pack(enc)) for m in msgs] + [bytes(msgs[0].pack(enc, force_mavlink1=True))]


def hostile_inputs(rnd: random.Random, n: int) -> list[bytes]:
    """n seeded hostile inputs for a service at sys 1 comp 1: random bytes, mutated valid
    frames, and valid frames (MAVLink 1 and 2) with fields no correct service may act on."""
    gcs = encoder(255, 190)
    valid = valid_frames(gcs)
    out: list[bytes] = []
    bad_f = [math.nan, math.inf, -math.inf]
    for _ in range(n):
        k = rnd.random()
        if k < 0.3:
            out.append(rnd.randbytes(rnd.randint(1, 280)))
        elif k < 0.65:
            b = bytearray(rnd.choice(valid))
            for _ in range(rnd.randint(1, 3)):
                b[rnd.randrange(len(b))] ^= rnd.randint(1, 255)
            if rnd.random() < 0.3:
                b = b[: rnd.randrange(len(b))]
            out.append(bytes(b))
        else:
            c = rnd.randrange(4)
            if c == 0:
                m = mav.MAVLink_param_set_message(1, 1, rnd.choice([b"VFO_KP", b"NOPE", b"WP_SPEED"]),
                                                  rnd.choice(bad_f + [-5.0, 1e12]), 9)
            elif c == 1:
                m = mav.MAVLink_command_long_message(1, 1, rnd.choice([400, 176, 300, 224]), 0,
                                                     *([rnd.choice(bad_f)] * 7))
            elif c == 2:
                m = mav.MAVLink_mission_count_message(1, 1, rnd.choice([65535, 20000]), 0)
            else:
                m = mav.MAVLink_mission_item_int_message(
                    1, 1, rnd.randrange(65536), rnd.randrange(256), rnd.randrange(65536), 0, 1,
                    rnd.choice(bad_f), math.nan, 0, 0, rnd.randrange(-2**31, 2**31), 0, 0, 0)
            out.append(bytes(m.pack(gcs, force_mavlink1=rnd.random() < 0.2 and m.id < 256)))
    return out
