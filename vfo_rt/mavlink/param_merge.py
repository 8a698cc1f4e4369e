"""The firmware's parameters next to the VFO ones, as one list from one component, sans-IO.

Ground stations (QGroundControl, MAVProxy) read the whole parameter list from the component
they talk to, the service. This merges:

- **one index space**: the VFO parameters keep indices 0..V-1; the firmware's follow at V..,
  in the firmware's own order; every PARAM_VALUE a station gets carries the merged
  param_count and index, whoever answered.
- **routing by name**: a PARAM_SET / PARAM_REQUEST_READ naming a VFO parameter goes to the VFO
  ParamServer; any other name goes to the firmware (by name: its indices are not ours). A
  read by index is translated through the merged table.
- **shadowing**: a firmware parameter with a VFO parameter's name (ArduPilot has WP_SPEED,
  FS_GCS_ENABLE, SYSID_THISMAV ...) is left out of the list; the VFO one is what the name means.
- **the firmware's list is fetched once** (PARAM_REQUEST_LIST, then the missing indices by
  PARAM_REQUEST_READ, bounded) and cached; a station's list request waits until the fetch ends
  (seconds) so its count never changes mid-list. Without an answering firmware (vfo-sim has no
  parameters) the list is the VFO one alone after `ABSENT_AFTER_S`, the request repeated every
  `ASK_EVERY_S` until then (one lost on a radio link is not taken for "no parameters").
- a firmware that answers only after that (it was still booting: asked again at its first
  heartbeat) is fetched then, and every station that had the VFO-only list is sent the merged
  one.
- a firmware PARAM_VALUE (answer to a forwarded set/read, or its own change) updates the cache
  and goes to the station that asked, or to all when nobody did, re-indexed.
- a firmware that rebooted on the same link (a serial line: the service's heartbeat goes on, so
  a station keeps the list it has) is fetched again, and each value that came back changed is
  sent to every station, as a change it made itself would be.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.param_server import ParamServer
from vfo_rt.mavlink.types import Outgoing, Peer, field_str, is_for_us, source_of

FETCH, READY = "fetch", "ready"
# ArduPilot SITL answers PARAM_REQUEST_LIST 1-7 ms after its first heartbeat; 1.5 s is 200x
# that and keeps a ground station that asks at link-up well inside its own retry timeouts.
ABSENT_AFTER_S = 1.5  # no firmware PARAM_VALUE at all this long after asking: no firmware params
ASK_EVERY_S = 0.5  # while nothing is heard, the list request is repeated this often
STALL_S = 1.0  # no progress this long while fetching: ask the missing indices
MISSING_PER_POLL = 20  # PARAM_REQUEST_READs per poll() while filling holes
FILL_ROUNDS = 3  # passes over the missing indices before the list is taken as it is
READ_TIMEOUT_S = 1.0  # a forwarded read unanswered this long is answered from the cache
LIST_BURST = 40  # PARAM_VALUEs per poll() while sending a merged list


@dataclass(slots=True)
class FwParam:
    value: float
    mav_type: int
    fw_index: int


@dataclass
class Routed:
    """What one input produced: messages for stations and messages for the firmware."""

    to_stations: list[Outgoing] = field(default_factory=list)
    to_firmware: list[Any] = field(default_factory=list)

    def __iadd__(self, other: Routed) -> Routed:
        self.to_stations += other.to_stations
        self.to_firmware += other.to_firmware
        return self


class ParamMerge:
    def __init__(self, vfo: ParamServer, fw_sysid: int = 1, fw_compid: int = 1) -> None:
        self.vfo = vfo
        self.fw_sysid, self.fw_compid = fw_sysid, fw_compid
        self.state = FETCH
        self.fw: dict[str, FwParam] = {}  # the firmware's parameters by name
        self.fw_count: int | None = None  # its param_count
        self._fw_names: dict[int, str] = {}  # its index -> name
        self._order: list[str] = []  # merged firmware part, in firmware index order
        self._index: dict[str, int] = {}  # firmware name -> merged index
        self._asked_s: float | None = None
        self._last_ask_s = 0.0
        self._progress_s = 0.0
        self._fill_rounds = 0
        self._lists: deque[tuple[int, Peer]] = deque()  # (merged index, peer) to send
        self._waiting_lists: list[Peer] = []  # asked before the fetch ended
        self._listed: list[Peer] = []  # stations that were sent a list (to re-list if it grows)
        self._reads: dict[str, list[tuple[Peer, float]]] = {}  # forwarded reads by name
        self._relist = False  # the firmware's count changed: list it again at poll()
        self._refetch = False  # fetching again after a reboot: changed values are told
        self._seen: set[int] = set()  # the indices heard again since the refetch began

    # ---- the merged table ------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self.vfo.store) + len(self._order)

    def name_at(self, index: int) -> str | None:
        v = len(self.vfo.store)
        if 0 <= index < v:
            return self.vfo.store.name_at(index)
        k = index - v
        return self._order[k] if 0 <= k < len(self._order) else None

    def index_of(self, name: str) -> int | None:
        if name in self.vfo.store:
            return self.vfo.store.index_of(name)
        return self._index.get(name)

    def is_vfo(self, name: str) -> bool:
        return name in self.vfo.store

    def _rebuild(self) -> None:
        v = len(self.vfo.store)
        self._order = [n for _, n in sorted(self._fw_names.items()) if not self.is_vfo(n)]
        self._index = {n: v + k for k, n in enumerate(self._order)}

    # ---- firmware side ---------------------------------------------------------------
    def start(self, now_s: float) -> list[Any]:
        """Fetch the firmware's list (at link-up, and after it rebooted)."""
        self._begin_fetch(now_s)
        self._last_ask_s = now_s
        return self._ask_list()

    def _begin_fetch(self, now_s: float) -> None:
        self.state, self._asked_s, self._progress_s, self._fill_rounds = FETCH, now_s, now_s, 0

    def _ask_list(self) -> list[Any]:
        return [mav.MAVLink_param_request_list_message(self.fw_sysid, self.fw_compid)]

    def handle_firmware(self, msg: Any, now_s: float) -> list[Outgoing]:
        """A PARAM_VALUE from the firmware: cached, and re-indexed for the station(s)."""
        if msg.get_type() != "PARAM_VALUE" or msg.get_srcSystem() != self.fw_sysid:
            return []
        name = field_str(msg.param_id)
        count, index = int(msg.param_count), int(msg.param_index)
        old = self.fw.get(name)
        known = old is not None
        if count != self.fw_count:
            if self.fw_count is None and self.state == READY:
                self._late_firmware(now_s)
            elif self.fw_count is not None:
                # its list changed size (ArduPilot adds parameters as its subsystems start,
                # 1224 -> 1240 on SITL): indices may have moved, so it is listed again
                self._fw_names = {}
                self._relist = True
                self._refetch = False  # listed again whole: no changes to tell one by one
                self.state = FETCH
            self.fw_count = count
        if 0 <= index < count:
            self._fw_names[index] = name
            if self._refetch:
                self._seen.add(index)
        elif known:
            index = self.fw[name].fw_index
        self.fw[name] = FwParam(float(msg.param_value), int(msg.param_type), index)
        self._progress_s = now_s
        if not known and index >= 0:
            self._rebuild()
        if self.state == FETCH:
            told = []
            if self._refetch and old is not None and old.value != msg.param_value \
                    and not self.is_vfo(name) and name in self._index:
                told = [Outgoing(self._value_msg(name), None)]  # changed across the reboot
            if len(self._heard()) >= count:  # every index
                self._ready()
            return told
        if self.is_vfo(name) or name not in self._index:
            return []  # shadowed: the name means the VFO parameter; or not in its list
        peers = [p for p, _ in self._reads.pop(name, [])]
        return [Outgoing(self._value_msg(name), p) for p in peers] or [
            Outgoing(self._value_msg(name), None)]

    def firmware_heard(self, now_s: float) -> list[Any]:
        """The firmware's first heartbeat. Taken to have no parameters (silent when asked: a
        serial link opens before an autopilot still booting talks), it is asked once more; an
        answer is then fetched as a late one (below)."""
        return self._ask_list() if self.state == READY and self.fw_count is None else []

    def firmware_restarted(self, now_s: float) -> list[Any]:
        """The firmware rebooted on the same link (its clock went back): a value that takes
        effect at boot, or a reset, may differ now, so its list is fetched again (stations
        asking meanwhile wait, as at link-up). A fetch under way goes on as it is; one taken
        to have no parameters is asked once, as at its first heartbeat."""
        if self.state != READY:
            return []
        if self.fw_count is None:
            return self._ask_list()
        self._refetch = True  # the table stays as it is until each index is heard again
        self._seen = set()
        return self.start(now_s)

    def _late_firmware(self, now_s: float) -> None:
        """The firmware answered after it was taken to have no parameters: it is fetched now
        (its list is under way, answering an ask: not asked again, or it would start over;
        holes are read by index as after a stall), and the merged table is listed again to
        every station that had the VFO-only one or is being sent it."""
        self._begin_fetch(now_s)
        for peer in [*self._listed, *(p for _, p in self._lists)]:
            if peer not in self._waiting_lists:
                self._waiting_lists.append(peer)
        self._lists.clear()

    def _ready(self) -> None:
        self.state = READY
        self._refetch = False
        self._rebuild()
        for peer in self._waiting_lists:
            self._queue_list(peer)
        self._waiting_lists.clear()

    def announce(self, name: str) -> Outgoing:
        """PARAM_VALUE of a VFO parameter the service changed itself (a command did), for
        every station, in the merged table's count and index."""
        return Outgoing(self._value_msg(name), None)

    # ---- station side ----------------------------------------------------------------
    def handle_station(self, msg: Any, now_s: float) -> Routed:
        t = msg.get_type()
        vfo, out = self.vfo, Routed()
        sysid, compid = vfo.sysid, vfo.compid
        if t == "PARAM_REQUEST_LIST":
            if is_for_us(msg, sysid, compid, allow_broadcast=True):
                if self.state == READY:
                    self._queue_list(source_of(msg))
                elif source_of(msg) not in self._waiting_lists:
                    self._waiting_lists.append(source_of(msg))
            out += self.poll(now_s)
            return out
        if t == "PARAM_REQUEST_READ":
            if not is_for_us(msg, sysid, compid, allow_broadcast=True):
                return out
            index = int(msg.param_index)
            name = field_str(msg.param_id) if index == -1 else self.name_at(index)
            if name is None:
                return out
            if self.is_vfo(name):
                out.to_stations += self._recount(vfo.handle(self._read_by_name(name, msg), now_s))
            elif name in self.fw or self.state == FETCH:
                self._reads.setdefault(name, []).append((source_of(msg), now_s))
                out.to_firmware.append(mav.MAVLink_param_request_read_message(
                    self.fw_sysid, self.fw_compid, name.encode(), -1))
            return out
        if t == "PARAM_SET":
            if not is_for_us(msg, sysid, compid, allow_broadcast=False):
                return out
            set_name = field_str(msg.param_id)
            # unknown: not in a fetched list, or no firmware parameter heard of at all yet
            unknown = set_name not in self.fw and (self.state == READY or self.fw_count is None)
            if self.is_vfo(set_name) or unknown:
                out.to_stations += self._recount(vfo.handle(msg, now_s))  # ours, or unknown
            else:
                out.to_firmware.append(mav.MAVLink_param_set_message(
                    self.fw_sysid, self.fw_compid, set_name.encode(), float(msg.param_value),
                    int(msg.param_type)))
            return out
        out.to_stations += vfo.handle(msg, now_s)  # FILE_TRANSFER_PROTOCOL: refused there
        return out

    def poll(self, now_s: float) -> Routed:
        out = Routed()
        if self._relist:
            self._relist = False
            for _, peer in self._lists:  # a list being sent would mix two tables: restart it
                if peer not in self._waiting_lists:
                    self._waiting_lists.append(peer)
            self._lists.clear()
            out.to_firmware += self.start(now_s)
        if self.state == FETCH and self._asked_s is not None:
            out.to_firmware += self._fetch_upkeep(now_s)
        for name, asks in list(self._reads.items()):  # unanswered forwarded reads: cache
            late = [a for a in asks if now_s - a[1] >= READ_TIMEOUT_S]
            if late:
                self._reads[name] = [a for a in asks if a not in late]
                if not self._reads[name]:
                    del self._reads[name]
                if name in self._index:
                    out.to_stations += [Outgoing(self._value_msg(name), p) for p, _ in late]
        for _ in range(min(LIST_BURST, len(self._lists))):
            index, peer = self._lists.popleft()
            listed = self.name_at(index)
            if listed is not None:
                out.to_stations.append(Outgoing(self._value_msg(listed), peer))
        return out

    # ---- internals -------------------------------------------------------------------
    def _fetch_upkeep(self, now_s: float) -> list[Any]:
        assert self._asked_s is not None
        if self.fw_count is None:
            if now_s - self._asked_s >= ABSENT_AFTER_S:
                self._ready()  # no firmware parameters: the VFO list alone
            elif now_s - self._last_ask_s >= ASK_EVERY_S:
                self._last_ask_s = now_s
                return self._ask_list()
            return []
        if now_s - self._progress_s < STALL_S:
            return []
        if self._fill_rounds >= FILL_ROUNDS:
            self._ready()  # the list as far as it came
            return []
        missing = self._missing(self.fw_count)
        batch = missing[:MISSING_PER_POLL]
        if len(missing) <= MISSING_PER_POLL:
            self._fill_rounds += 1
        self._progress_s = now_s
        return [mav.MAVLink_param_request_read_message(self.fw_sysid, self.fw_compid, b"", i)
                for i in batch]

    def _heard(self) -> set[int] | dict[int, str]:
        """The firmware's indices heard in this fetch (a refetch: since it began)."""
        return self._seen if self._refetch else self._fw_names

    def _missing(self, count: int) -> list[int]:
        """The firmware's indices not heard yet in this fetch."""
        heard = self._heard()
        return [i for i in range(count) if i not in heard]

    def _queue_list(self, peer: Peer) -> None:
        if peer not in self._listed:
            self._listed.append(peer)
        self._lists = deque(e for e in self._lists if e[1] != peer)
        self._lists.extend((i, peer) for i in range(self.count))

    def _value_msg(self, name: str) -> Any:
        if self.is_vfo(name):
            return self._recount([self.vfo.param_value_msg(name)])[0].msg
        p = self.fw[name]
        return mav.MAVLink_param_value_message(name.encode(), p.value, p.mav_type, self.count,
                                               self._index[name])

    def _recount(self, outs: list[Outgoing]) -> list[Outgoing]:
        """VFO answers carry the merged count (their indices are already the merged ones)."""
        res = []
        for o in outs:
            m = o.msg
            if m.get_type() == "PARAM_VALUE":
                m = mav.MAVLink_param_value_message(field_str(m.param_id).encode(),
                                                    m.param_value, m.param_type, self.count,
                                                    m.param_index)
            res.append(Outgoing(m, o.dest))
        return res

    def _read_by_name(self, name: str, msg: Any) -> Any:
        """The station's read, by name (a merged index means nothing to the VFO server)."""
        m = mav.MAVLink_param_request_read_message(msg.target_system, msg.target_component,
                                                   name.encode(), -1)
        m._header = msg._header  # keeps the source the answer goes back to
        return m
