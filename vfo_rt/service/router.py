"""Where each ground-station message goes, and who may send it.

`RULES` is the one table: a message type (or a `PREFIX_*` family) -> the destination that
handles it and whether it writes (changes mission, parameters, mode or arming: refused from
systems outside the allow-list). The first matching rule wins; types without a rule are
counted and dropped. Rules toward the firmware ("forward to the firmware", "forwarded from
the firmware") would be more destinations in the same table.

The router also drops our own messages echoed back, tracks the ground station's heartbeat
(for the FS_GCS failsafe), remembers which link each peer spoke on, and sends answers back
over that link.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.links import Link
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
                 handlers: dict[str, Handler], counters: _Counters, outbox: list[Outgoing]
                 ) -> None:
        self.sysid, self.compid = sysid, compid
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
