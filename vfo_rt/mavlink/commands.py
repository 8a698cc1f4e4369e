"""COMMAND_LONG / COMMAND_INT / SET_MODE handling, sans-IO.

`CommandServer.handle(msg, now_s)` decodes a command, asks the `VehicleControl` it was given
to carry it out, and returns the COMMAND_ACK (plus any reply the command asks for). Anything
not listed here is answered MAV_RESULT_UNSUPPORTED, as the command protocol requires.

A command the control answers MAV_RESULT_IN_PROGRESS (arming: the autopilot has not answered
yet) is remembered with the station that sent it; `finish()` gives that station the final
COMMAND_ACK later, as the long-running-command protocol says.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.telemetry import command_ack
from vfo_rt.mavlink.types import STATUSTEXT_LEN, Outgoing, Peer, is_for_us, source_of, statustext
from vfo_rt.mission.route import command_name

ARM_FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces (dis)arming

Result = tuple[int, str]  # (MAV_RESULT, reason for the operator; "" when accepted)


class VehicleControl(Protocol):
    """What the service offers the command core."""

    def arm(self, force: bool) -> Result: ...
    def disarm(self, force: bool) -> Result: ...
    def set_mode(self, custom_mode: int) -> Result: ...
    def mission_start(self, first_seq: int) -> Result: ...
    def set_mission_current(self, seq: int) -> Result: ...
    def request_message(self, msg_id: int, dest: Peer) -> tuple[int, list[Outgoing]]: ...
    def set_message_interval(self, msg_id: int, interval_us: float) -> Result: ...
    def fence_enable(self, enable: bool) -> Result: ...


# MAV_CMD_DO_FENCE_ENABLE param2: the fence types asked for (0: all). A rover's fence is its
# polygons and circles, enabled together (FENCE_ENABLE); it has no altitude fences.
_ZONE_TYPES = mav.FENCE_TYPE_POLYGON | mav.FENCE_TYPE_CIRCLE


class CommandServer:
    def __init__(self, sysid: int, compid: int, control: VehicleControl) -> None:
        self.sysid = sysid
        self.compid = compid
        self.control = control
        c = mav
        self._commands: dict[int, Callable[[Any, Peer], tuple[int, str, list[Outgoing]]]] = {
            c.MAV_CMD_COMPONENT_ARM_DISARM: self._arm,
            c.MAV_CMD_MISSION_START: self._mission_start,
            c.MAV_CMD_DO_SET_MODE: self._do_set_mode,
            c.MAV_CMD_DO_SET_MISSION_CURRENT: self._set_current,
            c.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            c.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_interval,
            c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._capabilities,
            c.MAV_CMD_GET_HOME_POSITION: self._home,  # deprecated; MAVProxy still asks so
            c.MAV_CMD_DO_FENCE_ENABLE: self._fence_enable,
        }
        self.refused = 0
        self.pending: dict[int, Peer] = {}  # command -> the station waiting for its final ACK

    def handle(self, msg: Any, now_s: float) -> list[Outgoing]:
        t = msg.get_type()
        if t == "SET_MODE":
            return self._set_mode_msg(msg)
        if t not in ("COMMAND_LONG", "COMMAND_INT"):
            return []
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=True):
            return []
        peer = source_of(msg)
        cmd = int(msg.command)
        fn = self._commands.get(cmd)
        if fn is None:
            extra: list[Outgoing] = []
            result, reason = mav.MAV_RESULT_UNSUPPORTED, f"{_name(cmd)} unsupported"
        else:
            try:
                result, reason, extra = fn(msg, peer)
            except (ValueError, OverflowError):  # NaN/inf/out-of-range params
                result, reason, extra = mav.MAV_RESULT_DENIED, f"{_name(cmd)}: bad parameter", []
        out = [Outgoing(command_ack(cmd, result, peer[0], peer[1]), peer)]
        if result == mav.MAV_RESULT_IN_PROGRESS:
            self.pending[cmd] = peer
        elif result != mav.MAV_RESULT_ACCEPTED:
            self.refused += 1
            if reason:
                out += statustext(mav.MAV_SEVERITY_WARNING, reason, peer)
        return out + extra

    def finish(self, cmd: int, result: int, reason: str = "") -> list[Outgoing]:
        """The final COMMAND_ACK of a command answered IN_PROGRESS (nothing if none waits)."""
        peer = self.pending.pop(cmd, None)
        if peer is None:
            return []
        out = [Outgoing(command_ack(cmd, result, peer[0], peer[1]), peer)]
        if result != mav.MAV_RESULT_ACCEPTED:
            self.refused += 1
            if reason:
                out += statustext(mav.MAV_SEVERITY_WARNING, reason, peer)
        return out

    # ---- commands ----------------------------------------------------------------------
    def _arm(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        force = _int(msg.param2) == ARM_FORCE_MAGIC
        p1 = _int(msg.param1)
        if p1 == 1:
            r, why = self.control.arm(force)
        elif p1 == 0:
            r, why = self.control.disarm(force)
        else:
            r, why = mav.MAV_RESULT_DENIED, f"arm: param1 must be 0 or 1, got {msg.param1}"
        return r, why, []

    def _mission_start(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        first = _int(msg.param1) if math.isfinite(msg.param1) else 0
        r, why = self.control.mission_start(max(first, 0))
        return r, why, []

    def _do_set_mode(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        if not _int(msg.param1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED, "set mode: only custom (Rover) modes", []
        r, why = self.control.set_mode(_int(msg.param2))
        return r, why, []

    def _set_current(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        r, why = self.control.set_mission_current(_int(msg.param1))
        return r, why, []

    def _request_message(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        msg_id = _int(msg.param1)
        r, replies = self.control.request_message(msg_id, peer)
        # An unknown id is a station's probe: the ACK's UNSUPPORTED says it, no STATUSTEXT.
        failed = r not in (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_UNSUPPORTED)
        return r, f"{_message_name(msg_id)} not available yet" if failed else "", replies

    def _capabilities(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        r, replies = self.control.request_message(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, peer)
        return r, "", replies

    def _home(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        r, replies = self.control.request_message(mav.MAVLINK_MSG_ID_HOME_POSITION, peer)
        return r, "" if r == mav.MAV_RESULT_ACCEPTED else "no home position yet", replies

    def _set_interval(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        r, why = self.control.set_message_interval(_int(msg.param1), float(msg.param2))
        return r, why, []

    def _fence_enable(self, msg: Any, peer: Peer) -> tuple[int, str, list[Outgoing]]:
        """0 off, 1 on, 2 the floor off (a rover has none: accepted, nothing changes), as
        ArduPilot answers them; param2 names fence types (0: all), which go together here."""
        action = _int(msg.param1)
        if action == 2:
            return mav.MAV_RESULT_ACCEPTED, "", []
        if action not in (0, 1):
            return mav.MAV_RESULT_DENIED, f"fence enable: param1 must be 0, 1 or 2, got " \
                f"{msg.param1:g}", []
        types = _int(msg.param2)
        if types < 0 or types > 0xFF:
            raise ValueError(types)
        if types and not types & _ZONE_TYPES:
            return mav.MAV_RESULT_ACCEPTED, "", []  # altitude fences only: none on a rover
        if types and types & _ZONE_TYPES != _ZONE_TYPES:
            return mav.MAV_RESULT_DENIED, "fence enable: polygons and circles go together", []
        r, why = self.control.fence_enable(action == 1)
        return r, why, []

    def _set_mode_msg(self, msg: Any) -> list[Outgoing]:
        # SET_MODE has no ACK of its own; ArduPilot answers it with a COMMAND_ACK whose
        # command is the message id, 11 (not MAV_CMD_DO_SET_MODE): so do we.
        if int(msg.target_system) != self.sysid:
            return []
        peer = source_of(msg)
        if not int(msg.base_mode) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            r, why = mav.MAV_RESULT_DENIED, "set mode: only custom (Rover) modes"
        else:
            r, why = self.control.set_mode(int(msg.custom_mode))
        out = [Outgoing(command_ack(mav.MAVLINK_MSG_ID_SET_MODE, r, peer[0], peer[1]), peer)]
        if r != mav.MAV_RESULT_ACCEPTED and why:
            out += statustext(mav.MAV_SEVERITY_WARNING, why, peer)
        return out


def _name(cmd: int) -> str:
    """`MAV_CMD_NAV_LOITER_TIME (19)`; without the MAV_CMD_ prefix when the full name would push
    a refusal past one 50-char STATUSTEXT (MAVLink 1 stations see only the first chunk)."""
    text = command_name(cmd)
    if len(text) + len(" unsupported") > STATUSTEXT_LEN:
        text = text.removeprefix("MAV_CMD_")
    return text


def _message_name(msg_id: int) -> str:
    cls = mav.mavlink_map.get(msg_id)
    return f"{cls.msgname} ({msg_id})" if cls is not None else f"message {msg_id}"


def _int(v: float) -> int:
    """A float command parameter as an int; raises ValueError for NaN/inf."""
    if not math.isfinite(v):
        raise ValueError(v)
    return int(round(v))
