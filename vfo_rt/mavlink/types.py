"""Small types and helpers shared by the sans-IO protocol cores (mission, parameters).

The cores never touch sockets or clocks: they take decoded pymavlink messages plus a time
value and return `Outgoing` messages; the I/O edge packs and routes them.
"""

from __future__ import annotations

import itertools
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mav

Peer = tuple[int, int]  # (sysid, compid) of a ground station or other MAVLink component

STATUSTEXT_LEN = 50  # STATUSTEXT.text is char[50]
# Long texts are split into chunks tied together by STATUSTEXT.id (MAVLink 2 extension); cap
# the number of chunks so one refusal can't flood a slow radio link.
STATUSTEXT_MAX_CHUNKS = 4


class Outgoing(NamedTuple):
    """A message to send: `dest` is the peer it answers, or None for all ground stations."""

    msg: Any  # a pymavlink MAVLink_message (not packed)
    dest: Peer | None


def source_of(msg: Any) -> Peer:
    return (int(msg.get_srcSystem()), int(msg.get_srcComponent()))


def is_for_us(msg: Any, sysid: int, compid: int, *, allow_broadcast: bool) -> bool:
    """Does `msg` address us? target_component 0 (MAV_COMP_ID_ALL) always matches; target_system
    0 only if `allow_broadcast` (read-only requests: a broadcast write could hit every vehicle)."""
    ts = int(getattr(msg, "target_system", 0))
    tc = int(getattr(msg, "target_component", 0))
    if ts != sysid and not (allow_broadcast and ts == 0):
        return False
    return tc in (compid, 0)


def field_str(value: Any) -> str:
    """A char[] field as str: pymavlink may hand over str or bytes, NUL padded or not."""
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(value).split("\x00", 1)[0]


_statustext_ids = itertools.count(1)


def statustext(severity: int, text: str, dest: Peer | None = None) -> list[Outgoing]:
    """STATUSTEXT message(s) for `text`: one if it fits in 50 chars, else chunks sharing a
    nonzero id (MAVLink 2 long-statustext), truncated with '...' past STATUSTEXT_MAX_CHUNKS."""
    raw = text.encode("ascii", errors="replace")
    if len(raw) <= STATUSTEXT_LEN:
        return [Outgoing(mav.MAVLink_statustext_message(severity, raw), dest)]
    # A receiver takes a chunk holding a NUL (i.e. shorter than 50) as the last one, so keep the
    # total one short of the cap, and end an exact multiple of 50 with an empty chunk.
    limit = STATUSTEXT_LEN * STATUSTEXT_MAX_CHUNKS - 1
    if len(raw) > limit:
        raw = raw[: limit - 3] + b"..."
    chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    if len(raw) % STATUSTEXT_LEN == 0:
        chunks.append(b"")
    # id is uint16 and 0 means "single chunk": wrap within 1..65535.
    msg_id = (next(_statustext_ids) - 1) % 65535 + 1
    return [
        Outgoing(mav.MAVLink_statustext_message(severity, chunk, msg_id, n), dest)
        for n, chunk in enumerate(chunks)
    ]
