"""Where each ground-station message goes, and who may send it.

What is forwarded and what the service owns is decided once, by `vfo_rt.mavlink.routing`
(`classify()`, both directions). For what the service owns, `RULES` says which handler takes
it: a message type (or a `PREFIX_*` family) -> the destination and whether it writes (changes
mission, parameters, mode or arming: refused from systems outside the allow-list). The first
matching rule wins; owned types without a rule are dropped.

Forwarding (`Forwarder`): a station's message for the autopilot is re-sent on the firmware
link with the station's own source ids, so the autopilot answers the station (its
COMMAND_ACK's target is the station's sysid/compid) and takes MANUAL_CONTROL from its
SYSID_MYGCS; a forwarded message always counts as a write (allow-list), and on a link that
signs only a signed frame is forwarded (the link drops most unsigned ones before the router
sees them; the few it lets in unsigned, such as SYSTEM_TIME, stop here). The autopilot's
telemetry is re-sent to every station (re-packed per link: signed there, sys/comp of the
service). Both directions are queued while the links are read and sent by `flush()` after the
control job, so forwarding never delays a setpoint; the queues are bounded.

The router also drops our own messages echoed back, tracks the ground station's heartbeat
(for the FS_GCS failsafe), remembers which link each peer spoke on, and sends answers back
over that link.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.links import Link
from vfo_rt.mavlink import routing
from vfo_rt.mavlink.types import Outgoing, Peer, statustext
from vfo_rt.service.oplog import log_protocol

log = logging.getLogger("vfo_rt.service.router")

COMPANION_COMPID = mav.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

# Destinations
MISSIONS, PARAMS, COMMANDS, GCS_HEARTBEAT = "missions", "params", "commands", "gcs heartbeat"
READ, WRITE = False, True


@dataclass(frozen=True, slots=True)
class Rule:
    match: str  # a message type, or "PREFIX_*"
    to: str  # a destination
    writes: bool = READ


RULES: tuple[Rule, ...] = (
    Rule("HEARTBEAT", GCS_HEARTBEAT),
    Rule("MISSION_COUNT", MISSIONS, WRITE),
    Rule("MISSION_ITEM", MISSIONS, WRITE),
    Rule("MISSION_ITEM_INT", MISSIONS, WRITE),
    Rule("MISSION_CLEAR_ALL", MISSIONS, WRITE),
    Rule("MISSION_SET_CURRENT", MISSIONS, WRITE),
    Rule("MISSION_*", MISSIONS),  # requests, acks: the upload/download dialogue
    Rule("PARAM_SET", PARAMS, WRITE),
    Rule("PARAM_*", PARAMS),
    Rule("FILE_TRANSFER_PROTOCOL", PARAMS),  # parameter download over MAVFTP
    Rule("COMMAND_LONG", COMMANDS, WRITE),
    Rule("COMMAND_INT", COMMANDS, WRITE),
    Rule("SET_MODE", COMMANDS, WRITE),
)


def rule_for(msg_type: str, rules: tuple[Rule, ...] = RULES) -> Rule | None:
    for r in rules:
        if r.match == msg_type or (r.match.endswith("*") and msg_type.startswith(r.match[:-1])):
            return r
    return None


Handler = Callable[[Any, float], list[Outgoing]]  # (message, wall_s) -> answers


class _Counters(Protocol):
    gcs_msgs: int
    gcs_refused: int
    bad_frames: int
    exceptions: int


class Router:
    def __init__(self, sysid: int, compid: int, gcs: list[Link], allow: frozenset[int] | None,
                 handlers: dict[str, Handler], counters: _Counters, outbox: list[Outgoing],
                 forwarder: Forwarder | None = None) -> None:
        self.sysid, self.compid = sysid, compid
        self.fwd = forwarder  # None: nothing is forwarded (no firmware link)
        self.gcs = gcs
        self.allow = allow  # None: everyone may write
        self.handlers = handlers
        self.counters = counters
        self.outbox = outbox
        self.peer_link: dict[Peer, Link] = {}
        self.gcs_seen_wall_s: float | None = None  # last GCS heartbeat
        self.gcs_lost = False
        self._rules: dict[str, Rule | None] = {}  # rule_for() per type seen
        self._refused_told: set[int] = set()
        self.debug = False  # -v: log each protocol message (vfo_rt.protocol)

    def handle(self, m: Any, link: Link, wall_s: float) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            self.counters.bad_frames += 1
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src[0] == self.sysid and src[1] in (self.compid, COMPANION_COMPID):
            return  # our own messages echoed back
        self.counters.gcs_msgs += 1
        self.peer_link[src] = link
        if self.fwd is not None:
            action = self.fwd.station_action(m)
            if action in (routing.FORWARD, routing.FORWARD_IDLE):
                # trust as for writes; on a signing link even the few types the service takes
                # unsigned (SYSTEM_TIME, RADIO_STATUS ...) go on only signed
                if (self.allow is not None and src[0] not in self.allow) or (
                        link.signing is not None and not getattr(m, "_signed", False)):
                    self.counters.gcs_refused += 1
                else:
                    self.outbox += self.fwd.from_station(m, action, src)
                return
            if action == routing.DROP:
                return
        if t in self._rules:
            rule = self._rules[t]
        else:
            rule = self._rules[t] = rule_for(t)
        if rule is None:
            return
        if rule.to == GCS_HEARTBEAT:
            self._heartbeat(m, wall_s)
            return
        if self.debug:
            log_protocol("from", f"{src[0]}/{src[1]} (via {link.url})", m)
        if rule.writes and self.allow is not None and src[0] not in self.allow:
            self.counters.gcs_refused += 1
            if src[0] not in self._refused_told:  # once per system, not per message
                self._refused_told.add(src[0])
                log.warning("ignoring writes (%s) from system %d on %s: not in --gcs-allow",
                            t, src[0], link.url)
            return
        try:
            out = self.handlers[rule.to](m, wall_s)
        except Exception:  # a protocol bug must not take the vehicle down
            self.counters.exceptions += 1
            log.exception("error handling %s", t)
            out = statustext(mav.MAV_SEVERITY_WARNING, f"Internal error handling {t}", src)
        self.outbox += out

    def _heartbeat(self, m: Any, wall_s: float) -> None:
        if m.type == mav.MAV_TYPE_GCS:
            self.gcs_seen_wall_s = wall_s
            if self.gcs_lost:
                self.gcs_lost = False
                self.outbox += statustext(mav.MAV_SEVERITY_INFO, "Ground station link back")

    def check_gcs_lost(self, wall_s: float, timeout_s: float) -> bool:
        """True once when the ground station's heartbeat has been missing for timeout_s."""
        if (self.gcs_seen_wall_s is None or self.gcs_lost
                or wall_s - self.gcs_seen_wall_s <= timeout_s):
            return False
        self.gcs_lost = True
        return True

    def send(self, o: Outgoing) -> None:
        """To the link the addressee spoke on, else to every ground-station link."""
        if o.dest is not None and o.dest in self.peer_link:
            self.peer_link[o.dest].send(o.msg)
        else:
            for link in self.gcs:
                link.send(o.msg)


# ---- forwarding between the autopilot and the stations ------------------------------------
QUEUE_LEN = 512  # per direction; more than this between two flushes is dropped and counted
_COMMANDS = ("COMMAND_LONG", "COMMAND_INT")
REFUSAL_TEXT_EVERY = 50


@dataclass
class ForwardStats:
    to_firmware: int = 0  # station messages sent on to the autopilot
    to_stations: int = 0  # autopilot messages sent on to the stations (once per message)
    answers: int = 0  # autopilot answers (COMMAND_ACK ...) routed back to the asking station
    refused_driving: int = 0  # FORWARD_IDLE messages refused while the service drives
    dropped: int = 0  # queue full, or the message would not pack


@dataclass
class Forwarder:
    """The forwarding half of the router; what to forward is `routing.classify()`'s answer.

    `driving()` says whether the service drives (FORWARD_IDLE refused); `fw_params` takes the
    autopilot's PARAM_VALUEs (the parameter merge) and returns what goes to the stations."""

    sysid: int
    compid: int
    vehicle: Link
    fw_sysid: int
    fw_compid: int
    driving: Callable[[], bool]
    fw_params: Handler | None = None
    stats: ForwardStats = field(default_factory=ForwardStats)
    # the autopilot's SYS_STATUS battery fields (voltage mV, current cA, remaining %), merged
    # into the service's SYS_STATUS; None until it sent one
    battery: tuple[int, int, int] | None = None
    _to_fw: deque[tuple[Any, Peer]] = field(default_factory=deque)
    _to_gcs: deque[Outgoing] = field(default_factory=deque)
    _fw_action: dict[str, str] = field(default_factory=dict)  # classify() per type seen
    _st_action: dict[str, str] = field(default_factory=dict)

    # ---- from a station (echoes dropped, allow-list checked by the router) ---------------
    def station_action(self, m: Any) -> str:
        t = m.get_type()
        if t in _COMMANDS:  # by command id (and message id for the stream commands)
            return routing.classify(m, routing.FROM_STATION)
        a = self._st_action.get(t)
        if a is None:
            a = self._st_action[t] = routing.classify(m, routing.FROM_STATION)
        return a

    def from_station(self, m: Any, action: str, src: Peer) -> list[Outgoing]:
        """Queue `m` for the autopilot; a FORWARD_IDLE one is refused while driving."""
        t = m.get_type()
        if action == routing.FORWARD_IDLE and self.driving():
            self.stats.refused_driving += 1
            # said once per REFUSAL_TEXT_EVERY: a joystick sends its MANUAL_CONTROL at 10 Hz+
            out = statustext(mav.MAV_SEVERITY_WARNING, f"{t} refused while driving", src) if (
                self.stats.refused_driving % REFUSAL_TEXT_EVERY == 1) else []
            if t in _COMMANDS:
                ack = mav.MAVLink_command_ack_message(int(m.command), mav.MAV_RESULT_DENIED,
                                                      0, 0, src[0], src[1])
                out.insert(0, Outgoing(ack, src))
            return out
        if (self.fw_sysid, self.fw_compid) != (self.sysid, self.compid) and getattr(
                m, "target_system", None) == self.sysid:
            m.target_system = self.fw_sysid  # addressed to "the rover": that is the autopilot
            if getattr(m, "target_component", None) == self.compid:
                m.target_component = self.fw_compid
        self._queue(self._to_fw, (m, src))
        return []

    # ---- from the autopilot (in the link reading path: a dict lookup, an append) -------
    def from_firmware(self, m: Any, wall_s: float) -> None:
        t = m.get_type()
        a = self._fw_action.get(t)
        if a is None:
            a = self._fw_action[t] = routing.classify(m, routing.FROM_FIRMWARE)
        if a == routing.FORWARD:
            dest = self._addressee(m)
            if dest != (self.sysid, COMPANION_COMPID):
                self._queue(self._to_gcs, Outgoing(m, dest))
        elif t == "COMMAND_ACK":
            dest = self._addressee(m)
            if dest is not None and dest[1] != COMPANION_COMPID and dest[1] != self.compid:
                self.stats.answers += 1  # the answer to a command forwarded for a station
                self._queue(self._to_gcs, Outgoing(m, dest))
        elif a == routing.MERGED:
            if m.get_srcSystem() == self.fw_sysid and m.get_srcComponent() == self.fw_compid:
                self.battery = (int(m.voltage_battery), int(m.current_battery),
                                int(m.battery_remaining))
        elif a == routing.PARAMS and self.fw_params is not None:
            try:
                outs = self.fw_params(m, wall_s)
            except Exception:  # a merge bug must not cost the rest of this read
                log.exception("firmware %s", t)
                self.stats.dropped += 1
                return
            for o in outs:
                self._queue(self._to_gcs, o)

    @staticmethod
    def _addressee(m: Any) -> Peer | None:
        ts = getattr(m, "target_system", 0)
        return (int(ts), int(getattr(m, "target_component", 0))) if ts else None

    # ---- out, after the control job ---------------------------------------------------
    def _queue(self, q: deque[Any], item: Any) -> None:
        if len(q) >= QUEUE_LEN:
            self.stats.dropped += 1
        else:
            q.append(item)

    def flush(self, router: Router) -> None:
        """Send what was queued: to the autopilot with the station's source ids (its answers
        then name the station), to the stations through the router."""
        mav_ = self.vehicle.mav
        while self._to_fw:
            m, src = self._to_fw.popleft()
            keep = mav_.srcSystem, mav_.srcComponent
            mav_.srcSystem, mav_.srcComponent = src
            try:
                self.vehicle.send(m)
                self.stats.to_firmware += 1
            except Exception:  # a field that will not pack: that message only
                self.stats.dropped += 1
            finally:
                mav_.srcSystem, mav_.srcComponent = keep
        while self._to_gcs:
            o = self._to_gcs.popleft()
            try:
                router.send(o)
                self.stats.to_stations += 1
            except Exception:
                self.stats.dropped += 1
