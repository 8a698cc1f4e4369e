"""MAVLink 2 message signing on the ground-station links.

With a key, the service signs everything it sends and takes unsigned or wrongly signed
messages only when they cannot change its state (heartbeats, RADIO_STATUS, read requests).
Everything else (mission upload/clear/set-current, PARAM_SET, COMMAND_LONG/INT, SET_MODE...)
must carry a valid signature with a time stamp newer than the last one seen from that sender:
replays are refused by pymavlink's per-stream time stamp check. Refusals are counted.

Key files hold the 32-byte secret, raw or as 64 hex digits. `vfo-rt keygen` writes one; with
`--passphrase` the key is SHA-256 of the passphrase, which is how MAVProxy's `signing setup`
derives its key, so both ends can share a passphrase instead of a file.

Sans IO: the links (vfo_rt.io.links, `Link.set_signing`) apply what is made here.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

KEY_LEN = 32
SIGNING_EPOCH_UNIX = 1420070400  # 2015-01-01, the MAVLink signing time base (10 us units)

# Messages taken without a (valid) signature: none of them changes mission, parameters,
# mode or arming. Everything not listed is refused unsigned.
UNSIGNED_OK = frozenset({
    mav.MAVLINK_MSG_ID_HEARTBEAT,
    mav.MAVLINK_MSG_ID_RADIO_STATUS,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST,
    mav.MAVLINK_MSG_ID_REQUEST_DATA_STREAM,
    mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,  # only ever refused (NAK) by the service
    mav.MAVLINK_MSG_ID_TIMESYNC,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME,
})  # fmt: skip


class SigningKeyError(ValueError):
    pass


def read_key(path: Path) -> bytes:
    """A key file: 32 raw bytes, or 64 hex digits (whitespace ignored)."""
    return parse_key(Path(path).read_bytes(), str(path))


def parse_key(data: bytes, source: str = "key") -> bytes:
    if len(data) == KEY_LEN:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"{source}: a signing key is {KEY_LEN} bytes (raw) or 64 hex digits")
    return key


def key_from_passphrase(passphrase: str) -> bytes:
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def write_key(path: Path, key: bytes) -> None:
    """Write a key as hex, readable by its owner only."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def signing_timestamp(now_unix_s: float | None = None) -> int:
    t = time.time() if now_unix_s is None else now_unix_s
    return int((t - SIGNING_EPOCH_UNIX) * 1e5)


def _allow_unsigned(_mav: Any, msg_id: int) -> bool:
    return msg_id in UNSIGNED_OK


def check_signature(signing: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's check, reordered: verify the signature BEFORE the time stamp is recorded.
    pymavlink records a stream's time stamp first, so one forged frame with a far-future time
    stamp would make the genuine sender's next frames look like replays. The links' parsers
    call this in place of MAVLink.check_signature."""
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if digest != bytes(msgbuf[-6:]):
        return False
    link_id = msgbuf[-13]
    t = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    key = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(key)
    if last is not None:
        if t <= last:
            return False  # a replay, or out of order
    elif t + 6_000_000 < signing.timestamp:  # a new stream more than a minute behind us
        return False
    signing.stream_timestamps[key] = t
    signing.timestamp = max(signing.timestamp, t)
    return True


def make_signing(key: bytes, link_id: int) -> Any:
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
    s = mav.MAVLinkSigning()
    s.secret_key = key
    s.link_id = link_id & 0xFF
    s.timestamp = signing_timestamp()
    s.sign_outgoing = True
    s.allow_unsigned_callback = _allow_unsigned
    return s


def link_signings(key: bytes, n_links: int) -> list[Any]:
    """One signing state per ground-station link (link ids 1..n), from a key file's content
    (32 raw bytes or 64 hex digits); the firmware link is not signed."""
    key = parse_key(key)
    return [make_signing(key, i + 1) for i in range(n_links)]


def refused_count(links: Iterable[Any]) -> int:
    """Messages refused for a missing or bad signature, over `links` (their `.signing`)."""
    n = 0
    for link in links:
        s = getattr(link, "signing", None)
        if s is not None:
            n += int(s.reject_count)
    return n
