"""Ground-station side of the MAVLink mission protocol (upload, download, clear).

Works over any pymavlink mavutil connection. Every wait is bounded: a reply is awaited at most
`timeout_s` (the protocol's item timeout, 1.5 s by default) and the request that should have
caused it is re-sent at most `retries` times, after which `MissionTransferError` is raised.
Retries are counted per step, so a whole transfer takes at most
(items + 1) * (retries + 1) * timeout_s even against a misbehaving peer.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.items import MissionItem, from_mavlink, to_mission_item, to_mission_item_int

ITEM_TIMEOUT_S = 1.5  # MAVLink mission protocol: default item/reply timeout
ITEM_RETRIES = 5  # ... and number of re-sends before giving up
REASON_WAIT_S = 0.5  # after a refusal, how long to wait for the STATUSTEXT that says why
STATUSTEXT_LEN = 50  # chars in one STATUSTEXT
_MISSION = mav.MAV_MISSION_TYPE_MISSION
_ACCEPTED = mav.MAV_MISSION_ACCEPTED

Progress = Callable[[int, int], None]


class MissionTransferError(RuntimeError):
    """A transfer failed. `result_code` is the MAV_MISSION_RESULT from the vehicle's MISSION_ACK,
    or None when no usable reply came (timeout, protocol violation)."""

    def __init__(self, result_code: int | None, message: str) -> None:
        self.result_code = result_code
        self.message = message
        super().__init__(message)

    @property
    def result_name(self) -> str | None:
        return None if self.result_code is None else result_name(self.result_code)


def result_name(code: int) -> str:
    entry = mav.enums["MAV_MISSION_RESULT"].get(code)
    return entry.name if entry is not None else f"MAV_MISSION_RESULT({code})"


def _refused(what: str, ack: Any, reason: str = "") -> MissionTransferError:
    code = int(ack.type)
    entry = mav.enums["MAV_MISSION_RESULT"].get(code)
    why = f" ({entry.description.rstrip('.')})" if entry is not None and entry.description else ""
    said = f'; the vehicle says: "{reason}"' if reason else ""
    return MissionTransferError(code, f"{what} refused: {result_name(code)}{why}{said}")


# --- connection helpers ----------------------------------------------------------------------


def connect(url: str, *, source_system: int = 255, source_component: int = 190) -> Any:
    """A mavutil connection speaking MAVLink 2 (needed for mission_type and MISSION_ITEM_INT
    round trips). mavutil picks the wire version from a process-wide environment variable; it
    flips it itself on the first MAVLink 2 frame, so setting it up front changes nothing else."""
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil.mavlink_connection(
        url, source_system=source_system, source_component=source_component
    )


def wait_heartbeat(conn: Any, target_system: int = 1, timeout_s: float = 5.0) -> Any | None:
    """First HEARTBEAT from `target_system` within `timeout_s`, else None. Sends a GCS heartbeat
    each second meanwhile so a peer reached by udpout/tcp learns our address."""
    deadline = time.monotonic() + timeout_s
    next_beat = 0.0
    while (now := time.monotonic()) < deadline:
        if now >= next_beat:
            conn.mav.send(
                mav.MAVLink_heartbeat_message(
                    mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
                )
            )
            next_beat = now + 1.0
        msg = conn.recv_match(
            type="HEARTBEAT", blocking=True, timeout=min(deadline, next_beat) - now
        )
        if msg is not None and msg.get_srcSystem() == target_system:
            return msg
    return None


# --- the protocol ----------------------------------------------------------------------------


class _Link:
    """Sends to one target and receives only what that target addresses to us."""

    def __init__(
        self, conn: Any, target_system: int, target_component: int, timeout_s: float,
        retries: int, mission_type: int = _MISSION,
    ) -> None:
        self.conn = conn
        self.mtype = mission_type
        self.ts = target_system
        self.tc = target_component
        self.timeout_s = timeout_s
        self.retries = retries
        self.texts: list[str] = []  # the target's STATUSTEXTs during this transfer
        self.warnings: list[str] = []  # those of them at WARNING severity or worse
        self._chunks: dict[int, dict[int, str]] = {}  # long STATUSTEXTs being reassembled
        self.drain()

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def _relevant(self, msg: Any) -> bool:
        if msg.get_srcSystem() != self.ts:
            return False
        if self.tc != 0 and msg.get_srcComponent() != self.tc:
            return False
        # Replies meant for another ground station on a shared link are not ours.
        to = int(getattr(msg, "target_system", 0))
        if to not in (0, self.conn.source_system):
            return False
        if msg.get_type() == "STATUSTEXT":  # the reason for a refusal, whatever the type
            return True
        return int(getattr(msg, "mission_type", _MISSION)) == self.mtype

    def drain(self, limit: int = 256) -> None:
        """Drop what is already queued (say, a late reply to an earlier transfer) so it cannot
        be taken for an answer to this one."""
        for _ in range(limit):
            if self.conn.recv_match(blocking=False) is None:
                return

    def recv(self, types: list[str], deadline: float | None = None) -> Any | None:
        """Next relevant message of `types` before `deadline` (default: one item timeout).
        The target's STATUSTEXTs met on the way are kept in `texts` (a vehicle says there why
        it refused a mission, right after the MISSION_ACK)."""
        if deadline is None:
            deadline = time.monotonic() + self.timeout_s
        want = [*types, "STATUSTEXT"]
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(type=want, blocking=True, timeout=left)
            if msg is None:
                return None
            if not self._relevant(msg):
                continue
            if msg.get_type() == "STATUSTEXT":
                self._note(msg)
                if "STATUSTEXT" not in types:
                    continue
            return msg
        return None

    def _note(self, msg: Any) -> None:
        """Keep a STATUSTEXT; MAVLink 2 long texts come in 50-char chunks sharing a nonzero
        id, the last one shorter than 50 chars."""
        text = str(msg.text).rstrip("\x00")
        mid = int(getattr(msg, "id", 0) or 0)
        if mid:
            parts = self._chunks.setdefault(mid, {})
            parts[int(getattr(msg, "chunk_seq", 0))] = text
            if len(text) >= STATUSTEXT_LEN:
                return  # more to come
            text = "".join(parts[k] for k in sorted(parts))
            del self._chunks[mid]
        text = text.strip()
        if text and len(self.texts) < 32:
            self.texts.append(text)
            if int(getattr(msg, "severity", mav.MAV_SEVERITY_INFO)) <= mav.MAV_SEVERITY_WARNING:
                self.warnings.append(text)

    def _await_text(self, wait_s: float) -> None:
        deadline = time.monotonic() + wait_s
        while not self.texts and self.recv(["STATUSTEXT"], deadline) is not None:
            pass

    def reason(self) -> str:
        """Why the target refused: the first warning-or-worse STATUSTEXT complete within
        REASON_WAIT_S (or seen already), else its first text. A refusal is said as a warning
        or an error; an unrelated INFO text (a stream rate, a way-point reached) that happens
        to arrive meanwhile is no reason."""
        deadline = time.monotonic() + REASON_WAIT_S
        while not self.warnings and self.recv(["STATUSTEXT"], deadline) is not None:
            pass
        if self.warnings:
            return self.warnings[0]
        return self.texts[0] if self.texts else ""

    def texts_so_far(self, wait_s: float = 0.0) -> list[str]:
        """What the target has said: those seen, plus any already queued; with wait_s, wait
        up to that long for a first one if none came yet."""
        if wait_s > 0.0:
            self._await_text(wait_s)
        for _ in range(64):
            msg = self.conn.recv_match(type="STATUSTEXT", blocking=False)
            if msg is None:
                break
            if self._relevant(msg):
                self._note(msg)
        return list(self.texts)

    def exchange(
        self,
        request: Any,
        types: list[str],
        what: str,
        accept: Callable[[Any], bool] = lambda m: True,
    ) -> Any:
        """Send `request` and wait for an accepted reply, re-sending on each timeout."""
        for _ in range(self.retries + 1):
            self.send(request)
            deadline = time.monotonic() + self.timeout_s
            while (msg := self.recv(types, deadline)) is not None:
                if accept(msg):
                    return msg
        raise MissionTransferError(
            None,
            f"{what}: no reply from system {self.ts} after {self.retries + 1} tries "
            f"of {self.timeout_s:g} s",
        )


def _f32(value: float) -> float:
    # MAVLink carries these as float32: report the shortest decimal that float32 value stands
    # for (0.005, not 0.004999999888241291), so download -> file -> upload is exact.
    return float(str(np.float32(value)))


def _tidy(item: MissionItem, legacy: bool) -> MissionItem:
    fields = {n: _f32(getattr(item, n)) for n in ("param1", "param2", "param3", "param4", "z")}
    if legacy:  # float x/y too; MISSION_ITEM_INT x/y are exact scaled integers
        fields.update(x=_f32(item.x), y=_f32(item.y))
    return replace(item, **fields)


def upload(
    conn: Any,
    items: Sequence[MissionItem],
    *,
    target_system: int = 1,
    target_component: int = 1,
    timeout_s: float = ITEM_TIMEOUT_S,
    retries: int = ITEM_RETRIES,
    progress: Progress | None = None,
    said_wait_s: float = 0.0,
    mission_type: int = _MISSION,
) -> list[str]:
    """Write `items` (row 0 = home, renumbered in the given order) to the vehicle's mission.
    Returns what the vehicle said meanwhile (STATUSTEXT; vfo-rt says the planned mission's size
    and predicted time once its prediction is in, after the ACK: `said_wait_s` waits up to that
    long for it). A refusal raises MissionTransferError with the vehicle's reason in it.
    `mission_type`: another plan (MAV_MISSION_TYPE_FENCE: the fence items, no home row)."""
    link = _Link(conn, target_system, target_component, timeout_s, retries, mission_type)
    rows = [
        it
        if it.seq == i and it.mission_type == mission_type
        else replace(it, seq=i, mission_type=mission_type)
        for i, it in enumerate(items)
    ]
    total = len(rows)
    if total > 0xFFFF:  # MISSION_COUNT.count is uint16
        raise ValueError(f"{total} items: a MAVLink mission holds at most 65535")
    count_msg = mav.MAVLink_mission_count_message(
        target_system, target_component, total, mission_type)
    types = ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"]
    last: Any = count_msg  # what to re-send if the vehicle goes quiet
    sent = 0  # rows sent so far (highest requested seq + 1)
    tries = 0
    link.send(count_msg)
    # Each pass either advances, spends a retry or ends the transfer, so this bound is never
    # the one that stops a sane exchange; it only makes the loop visibly finite.
    for _ in range((total + 1) * (retries + 2)):
        msg = link.recv(types)
        if msg is None:
            tries += 1
            if tries > retries:
                raise MissionTransferError(
                    None,
                    f"upload: no {'request' if sent < total else 'MISSION_ACK'} from "
                    f"system {target_system} after {sent} of {total} items",
                )
            link.send(last)
            continue
        if msg.get_type() == "MISSION_ACK":
            if msg.type != _ACCEPTED:
                raise _refused("upload", msg, link.reason())
            if sent < total:
                raise MissionTransferError(
                    None, f"upload: vehicle acknowledged after only {sent} of {total} items"
                )
            if progress is not None:
                progress(total, total)
            return link.texts_so_far(said_wait_s)
        seq = int(msg.seq)
        if seq >= total:
            raise MissionTransferError(
                None, f"upload: vehicle requested item {seq} of a {total}-item mission"
            )
        if seq + 1 > sent:  # progress: a new item, so the retry budget starts afresh
            sent, tries = seq + 1, 0
            if progress is not None and seq > 0:
                progress(seq, total)
        else:  # the vehicle repeats a request: our item was lost
            tries += 1
            if tries > retries:
                raise MissionTransferError(
                    None, f"upload: item {seq} requested {tries} times, giving up"
                )
        encode = to_mission_item_int if msg.get_type() == "MISSION_REQUEST_INT" else to_mission_item
        last = encode(rows[seq], target_system, target_component)
        link.send(last)
    raise MissionTransferError(None, f"upload: no progress after {sent} of {total} items")


def download(
    conn: Any,
    *,
    target_system: int = 1,
    target_component: int = 1,
    timeout_s: float = ITEM_TIMEOUT_S,
    retries: int = ITEM_RETRIES,
    progress: Progress | None = None,
    mission_type: int = _MISSION,
) -> list[MissionItem]:
    """Read the vehicle's mission (row 0 = home), or another plan type's items."""
    link = _Link(conn, target_system, target_component, timeout_s, retries, mission_type)
    count = link.exchange(
        mav.MAVLink_mission_request_list_message(target_system, target_component, mission_type),
        ["MISSION_COUNT", "MISSION_ACK"],
        "download: MISSION_REQUEST_LIST",
    )
    if count.get_type() == "MISSION_ACK":
        raise _refused("download", count, link.reason())
    total = int(count.count)
    items: list[MissionItem] = []
    for seq in range(total):
        msg = link.exchange(
            mav.MAVLink_mission_request_int_message(
                target_system, target_component, seq, mission_type),
            ["MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"],
            f"download: item {seq}",
            accept=lambda m, s=seq: m.get_type() == "MISSION_ACK" or int(m.seq) == s,
        )
        if msg.get_type() == "MISSION_ACK":
            raise _refused("download", msg, link.reason())
        items.append(_tidy(from_mavlink(msg), msg.get_type() == "MISSION_ITEM"))
        if progress is not None:
            progress(seq + 1, total)
    if total:  # tells the vehicle the transfer is complete; nothing to ack for an empty list
        link.send(
            mav.MAVLink_mission_ack_message(
                target_system, target_component, _ACCEPTED, mission_type)
        )
    return items


def clear(
    conn: Any,
    *,
    target_system: int = 1,
    target_component: int = 1,
    timeout_s: float = ITEM_TIMEOUT_S,
    retries: int = ITEM_RETRIES,
    mission_type: int = _MISSION,
) -> None:
    """Delete the vehicle's mission (or another plan type)."""
    link = _Link(conn, target_system, target_component, timeout_s, retries, mission_type)
    ack = link.exchange(
        mav.MAVLink_mission_clear_all_message(target_system, target_component, mission_type),
        ["MISSION_ACK"],
        "clear: MISSION_CLEAR_ALL",
    )
    if ack.type != _ACCEPTED:
        raise _refused("clear", ack, link.reason())
