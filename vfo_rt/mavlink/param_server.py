"""Vehicle side of the MAVLink parameter protocol, sans-IO, encoded the way ArduPilot does.

- param_value carries the numeric value as a float (ints are cast, not bit-reinterpreted as
  PX4 does); param_type says REAL32 / INT32 / INT8. A GCS that sends an int bit-wise gets a
  tiny non-integral float, which is refused rather than misread.
- PARAM_SET is answered by a broadcast PARAM_VALUE, so every GCS's cache follows. A refused
  set gets the unchanged value (to the requester) plus a STATUSTEXT saying why.
- Reads of unknown names/indices get no answer (ArduPilot's and the spec's behaviour; GCSes
  probe names that may not exist, so a STATUSTEXT per probe would be noise). A PARAM_SET of an
  unknown name gets a STATUSTEXT only: the user typed it and should learn it went nowhere.
- MAVProxy first asks for the list over MAVFTP; `ftp_refusal` NAKs that at once so it falls
  back to PARAM_REQUEST_LIST without waiting for its FTP timeouts.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mavlink.types import Outgoing, Peer, field_str, is_for_us, source_of, statustext

# MAVFTP (mavlink.io "File Transfer Protocol"): payload header is
# seq u16, session u8, opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8,
# offset u32, then data; a NAK has size 1 (2 for FailErrno) and the error code in data[0].
FTP_HEADER = struct.Struct("<HBBBBBBI")
FTP_PAYLOAD_LEN = 251
FTP_OP_NAK = 129
FTP_OP_ACK = 128
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10
# Requests that name a file get FileNotFound: it is what MAVProxy expects when the @PARAM
# file is absent and makes it fall back. Anything else is a command we don't implement.
_FTP_FILE_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14})
_FTP_SESSION_OPS = frozenset({1, 2})  # TerminateSession, ResetSessions


def ftp_refusal(msg: Any) -> list[Outgoing]:
    """NAK for a FILE_TRANSFER_PROTOCOL request (the caller has checked it is addressed to us);
    session resets are ACKed.

    The reply's seq is the request's + 1 (MAVProxy matches replies that way); NAKs and ACKs
    themselves (opcode >= 128) are not requests and get nothing."""
    payload = bytes(bytearray(msg.payload))[:FTP_PAYLOAD_LEN].ljust(FTP_HEADER.size, b"\x00")
    seq, session, opcode, _size, _req, _burst, _pad, offset = FTP_HEADER.unpack_from(payload)
    if opcode >= FTP_OP_ACK:
        return []
    reply_seq = (seq + 1) & 0xFFFF
    if opcode in _FTP_SESSION_OPS:
        # No sessions are ever open, so closing them trivially succeeds (spec: ACK, no data).
        body = FTP_HEADER.pack(reply_seq, session, FTP_OP_ACK, 0, opcode, 0, 0, offset)
    else:
        error = FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_FILE_OPS else FTP_ERR_UNKNOWN_COMMAND
        header = FTP_HEADER.pack(reply_seq, session, FTP_OP_NAK, 1, opcode, 0, 0, offset)
        body = header + bytes([error])
    body = body.ljust(FTP_PAYLOAD_LEN, b"\x00")
    peer = source_of(msg)
    reply = mav.MAVLink_file_transfer_protocol_message(0, peer[0], peer[1], list(body))
    return [Outgoing(reply, peer)]


class ParamServer:
    def __init__(self, store: ParamStore, sysid: int, compid: int, burst: int | None = None):
        """`burst`: PARAM_VALUEs per handle()/poll() call while sending the list; None sends
        the whole list from handle() (the table is small)."""
        self.store = store
        self.sysid = sysid
        self.compid = compid
        self.burst = burst
        self._pending: deque[tuple[int, Peer]] = deque()
        self._handlers: dict[str, Callable[[Any], list[Outgoing]]] = {
            "PARAM_REQUEST_LIST": self._on_request_list,
            "PARAM_REQUEST_READ": self._on_request_read,
            "PARAM_SET": self._on_set,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }

    def handle(self, msg: Any, now_s: float) -> list[Outgoing]:
        handler = self._handlers.get(msg.get_type())
        return handler(msg) if handler else []

    def poll(self, now_s: float) -> list[Outgoing]:
        """Next slice of a paced list send."""
        return self._drain()

    def param_value_msg(self, name: str, dest: Peer | None = None) -> Outgoing:
        """PARAM_VALUE for `name` (also for the service to announce a change it made)."""
        d = self.store.definition(name)
        value = float(self.store.get(name))
        msg = mav.MAVLink_param_value_message(
            name.encode("ascii"), value, d.mav_type, len(self.store), self.store.index_of(name)
        )
        return Outgoing(msg, dest)

    # ---- handlers ----------------------------------------------------------------------

    def _on_request_list(self, msg: Any) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=True):
            return []
        peer = source_of(msg)
        # A repeated request from the same peer restarts its list instead of doubling it.
        self._pending = deque(p for p in self._pending if p[1] != peer)
        self._pending.extend((i, peer) for i in range(len(self.store)))
        return self._drain()

    def _on_request_read(self, msg: Any) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=True):
            return []
        index = int(msg.param_index)
        name = field_str(msg.param_id) if index == -1 else self.store.name_at(index)
        if name is None or name not in self.store:
            return []
        return [self.param_value_msg(name, source_of(msg))]

    def _on_set(self, msg: Any) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=False):
            return []
        peer = source_of(msg)
        name = field_str(msg.param_id)
        if name not in self.store:
            return statustext(mav.MAV_SEVERITY_WARNING, f"Unknown parameter {name}", peer)
        ok, reason = self.store.set(name, float(msg.param_value))
        if not ok:
            return [
                self.param_value_msg(name, peer),
                *statustext(mav.MAV_SEVERITY_WARNING, f"{name} not set: {reason}", peer),
            ]
        out = [self.param_value_msg(name, None)]
        if self.store.definition(name).restart_required:
            out += statustext(mav.MAV_SEVERITY_INFO, f"{name} takes effect at restart", peer)
        return out

    def _on_ftp(self, msg: Any) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=False):
            return []
        return ftp_refusal(msg)

    def _drain(self) -> list[Outgoing]:
        n = len(self._pending) if self.burst is None else min(self.burst, len(self._pending))
        out = []
        for _ in range(n):
            index, peer = self._pending.popleft()
            name = self.store.name_at(index)
            if name is not None:
                out.append(self.param_value_msg(name, peer))
        return out
