"""The operator's log: what the service tells ground stations, and its state changes.

Everything goes through the standard `logging` module (journald, a file handler or stderr
work unchanged). STATUSTEXTs are logged where the service sends them (`log_statustexts`,
from Service.flush), driving-state transitions where the state table is applied
(`log_transition`, Driving's on_change): one place each, no copy at the call sites.
"""

from __future__ import annotations

import logging
from enum import Enum
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.types import Outgoing

said = logging.getLogger("vfo_rt.status")  # the STATUSTEXTs, as the ground stations read them
state_log = logging.getLogger("vfo_rt.state")  # driving-state and firmware-state changes
protocol_log = logging.getLogger("vfo_rt.protocol")  # -v: protocol messages, both ways

_StatusText = mav.MAVLink_statustext_message
_REGION = {"Phase": "mission", "Engagement": "arming", "Odometry": "odometry", "Stop": "stop mode",
           "Geofence": "fence"}
# Ground-station protocol messages shown with -v (telemetry and heartbeats are not)
_PROTOCOL_PREFIXES = ("MISSION_", "PARAM_", "COMMAND_")


def level_of(severity: int) -> int:
    """The logging level matching a MAV_SEVERITY."""
    if severity <= mav.MAV_SEVERITY_CRITICAL:
        return logging.CRITICAL
    if severity == mav.MAV_SEVERITY_ERROR:
        return logging.ERROR
    if severity == mav.MAV_SEVERITY_WARNING:
        return logging.WARNING
    if severity == mav.MAV_SEVERITY_DEBUG:
        return logging.DEBUG
    return logging.INFO  # NOTICE, INFO


def log_statustexts(out: list[Outgoing]) -> None:
    """Log the STATUSTEXTs in `out` (chunks of one long text joined) at their severity."""
    parts: list[bytes] = []
    chunk_id = 0
    for o in out:
        m = o.msg
        if not isinstance(m, _StatusText):
            continue
        text = m.text if isinstance(m.text, bytes) else str(m.text).encode()
        text = text.split(b"\0", 1)[0]
        if m.id and m.id == chunk_id:  # the next chunk of the text being joined
            parts.append(text)
        else:
            parts = [text]
            chunk_id = m.id
        if not m.id or len(text) < 50:  # a single text, or the last chunk (shorter than 50)
            said.log(level_of(m.severity), "%s", b"".join(parts).decode("ascii", "replace"))
            parts, chunk_id = [], 0


def log_protocol(direction: str, where: str, m: Any) -> None:
    """-v: one ground-station protocol message (mission, parameter, command)."""
    if m.get_type().startswith(_PROTOCOL_PREFIXES):
        protocol_log.debug("%s %s: %s", direction, where, m)


def log_transition(region_from: Enum, region_to: Enum, event: Enum) -> None:
    """One region of the driving state machine moved (Driving.on_change)."""
    region = _REGION.get(type(region_from).__name__, type(region_from).__name__)
    a, b = (str(s.value).removeprefix(region + " ") for s in (region_from, region_to))
    if event.value in (region_to.value, b):  # "odometry: ok -> lost", not "(odometry lost)"
        state_log.info("%s: %s -> %s", region, a, b)
    else:
        state_log.info("%s: %s -> %s (%s)", region, a, b, event.value)
