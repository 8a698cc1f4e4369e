"""An in-memory Link for service tests: bytes in through the real MAVLink parser, bytes out."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.links import Link


class ByteLink(Link):
    def __init__(self, source_system: int = 1, source_component: int = 1) -> None:
        super().__init__("bytes:", source_system, source_component)
        self.inbox: list[bytes] = []
        self.sent: list[bytes] = []
        self.connected = True

    def fileno(self) -> int | None:
        return None

    def _poll(self, now_s: float, max_bytes: int, out: list) -> None:
        while self.inbox:
            self._feed(self.mav, self.inbox.pop(0), None, out)

    def _write(self, data: bytes) -> bool:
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
