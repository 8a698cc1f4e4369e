"""Vehicle side of the MAVLink mission protocol, sans-IO.

`MissionServer.handle(msg, now_s)` takes decoded pymavlink messages, `poll(now_s)` drives the
upload retries; both return `Outgoing` messages and never block. Facts from the mavlink.io
"Mission Protocol" page that shape it:

- An upload replaces the active mission only once it is complete and accepted; an error, a
  cancel or a timeout leaves the old mission untouched.
- Out-of-sequence items are dropped and the expected one is re-requested.
- Timeouts: 250 ms for mission items, 1500 ms default, at most 5 retries.
- Download is client driven and stateless here: MAVProxy requests several items at once and
  never sends the final MISSION_ACK, so nothing may wait for that ACK.

Row 0 of the mission is home, as on ArduPilot. MAV_MISSION_TYPE_MISSION is stored, and any
plan type the owner registers (`register_plan`: the service registers FENCE, whose items have
no home row) with its own validate/replace/clear callbacks, through the same upload state
machine (one upload at a time, whatever its type). A type not registered (RALLY; FENCE when
not registered) is answered as ArduPilot answers for an empty plan: download gives count 0,
clearing and uploading count 0 are accepted, any other upload is refused with
MAV_MISSION_UNSUPPORTED.
Legacy MISSION_REQUEST is answered with a float MISSION_ITEM, as ArduPilot does (the current
spec would answer with MISSION_ITEM_INT, which old clients asking MISSION_REQUEST don't expect).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink.types import Outgoing, Peer, is_for_us, source_of, statustext
from vfo_rt.mission.items import MissionItem, from_mavlink, to_mission_item, to_mission_item_int
from vfo_rt.mission.route import rejection_text

log = logging.getLogger(__name__)

ITEM_TIMEOUT_S = 0.25  # mavlink.io mission protocol: "Timeout (mission items): 250 ms"
MAX_RETRIES = 5  # mavlink.io mission protocol: "Retries (max): 5"
DEFAULT_MAX_ITEMS = 10000
NO_MISSION_TOTAL = 0xFFFF  # MISSION_CURRENT.total: UINT16_MAX = no mission on the vehicle

_MISSION = mav.MAV_MISSION_TYPE_MISSION
_ALL = mav.MAV_MISSION_TYPE_ALL
_EMPTY_PLANS = frozenset({mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY})


class MissionRejected(Exception):
    """Raised by the validator (or on_clear) to refuse: `result` is a MAV_MISSION_RESULT."""

    def __init__(self, result: int, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.result = result
        self.message = message
        self.seq = seq

    def describe(self) -> str:
        return f"item {self.seq}: {self.message}" if self.seq is not None else self.message


@dataclass
class _Plan:
    """One stored plan type: its items and the owner's callbacks (see MissionServer)."""

    name: str  # "Mission", "Fence": the operator's word for it
    validate: Callable[[list[MissionItem]], object]
    on_replace: Callable[[list[MissionItem], object], int | None]
    on_clear: Callable[[], None] | None = None
    items: list[MissionItem] = field(default_factory=list)
    max_items: int | None = None  # None: the server's

    def rejected(self, detail: str) -> str:
        return rejection_text(detail) if self.name == "Mission" else f"{self.name} rejected: {detail}"


@runtime_checkable
class Pending(Protocol):
    """A validator's answer still being worked out (e.g. a concurrent.futures.Future):
    poll() asks done() and then takes result(), the plan, or raises MissionRejected."""

    def done(self) -> bool: ...

    def result(self) -> object: ...


@dataclass
class _Upload:
    peer: Peer
    count: int
    mtype: int
    next_resend_s: float
    last_progress_s: float
    items: list[MissionItem] = field(default_factory=list)
    legacy: bool | None = None  # first item was a float MISSION_ITEM -> ask with MISSION_REQUEST
    retries: int = 0
    pending: Pending | None = None  # all items in, the validator still deciding


@dataclass(frozen=True)
class _Finished:
    """The last upload's outcome, to repeat the ACK if the client re-sends its last item
    (it does that when our ACK got lost)."""

    peer: Peer
    count: int
    result: int
    mtype: int


class MissionServer:
    def __init__(
        self,
        sysid: int,
        compid: int,
        validate: Callable[[list[MissionItem]], object],
        on_replace: Callable[[list[MissionItem], object], int | None],
        on_clear: Callable[[], None] | None = None,
        on_set_current: Callable[[int], bool] | None = None,
        *,
        max_items: int = DEFAULT_MAX_ITEMS,
        item_timeout_s: float = ITEM_TIMEOUT_S,
        max_retries: int = MAX_RETRIES,
    ) -> None:
        """`validate(items)` returns a plan or raises MissionRejected; `on_replace(items, plan)`
        runs before the new mission becomes active here (if it raises, nothing changes) and
        may return the seq to make current (None: the first item after home);
        `on_clear()` may raise MissionRejected to refuse; `on_set_current(seq)` returns False
        to refuse."""
        self.sysid = sysid
        self.compid = compid
        self._plans: dict[int, _Plan] = {
            _MISSION: _Plan("Mission", validate, on_replace, on_clear)}
        self._on_set_current = on_set_current
        self.max_items = max_items
        self.item_timeout_s = item_timeout_s
        self.max_retries = max_retries
        self._current = 0
        self.validator_errors = 0  # validator bugs caught (each a refusal): must stay 0
        self._upload: _Upload | None = None
        self._finished: _Finished | None = None
        self._handlers: dict[str, Callable[[Any, float], list[Outgoing]]] = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current_msg,
        }

    def register_plan(
        self,
        mtype: int,
        name: str,
        validate: Callable[[list[MissionItem]], object],
        on_replace: Callable[[list[MissionItem], object], None],
        on_clear: Callable[[], None] | None = None,
        max_items: int | None = None,
    ) -> None:
        """Store plans of `mtype` (e.g. MAV_MISSION_TYPE_FENCE), with callbacks as the
        mission's: an upload replaces the stored plan only once complete and validated.
        A MISSION_COUNT above `max_items` (default: the server's) is refused at once."""
        if mtype in (_MISSION, _ALL):
            raise ValueError(f"plan type {mtype} can't be registered")
        self._plans[mtype] = _Plan(name, validate, on_replace, on_clear, max_items=max_items)

    # ---- state -------------------------------------------------------------------------

    @property
    def _mission(self) -> list[MissionItem]:
        return self._plans[_MISSION].items

    @property
    def mission(self) -> list[MissionItem]:
        return list(self._mission)

    def plan(self, mtype: int) -> list[MissionItem]:
        """The stored items of a plan type ([] for one not registered)."""
        p = self._plans.get(mtype)
        return list(p.items) if p is not None else []

    @property
    def current_seq(self) -> int:
        return self._current

    @property
    def upload_peer(self) -> Peer | None:
        return self._upload.peer if self._upload else None

    def restore(self, items: Sequence[MissionItem], current_seq: int = 0,
                mtype: int = _MISSION) -> None:
        """Install a plan without protocol or callbacks (e.g. the persisted one at start)."""
        self._plans[mtype].items = [it.with_seq(i) for i, it in enumerate(items)]
        if mtype == _MISSION:
            self._current = current_seq if 0 <= current_seq < len(self._mission) else 0

    # ---- entry points ------------------------------------------------------------------

    def handle(self, msg: Any, now_s: float) -> list[Outgoing]:
        handler = self._handlers.get(msg.get_type())
        return handler(msg, now_s) if handler else []

    def poll(self, now_s: float) -> list[Outgoing]:
        up = self._upload
        if up is None:
            return []
        if up.pending is not None:  # every item is in: no retries, the answer comes when known
            if not up.pending.done():
                return []
            self._upload = None
            return self._decide(up, up.pending.result)
        # Give up on no progress for the whole retry budget, also when a client keeps sending
        # wrong items (each re-request resets the resend timer, not the progress clock).
        stalled = now_s - up.last_progress_s >= self.item_timeout_s * (self.max_retries + 1)
        if now_s < up.next_resend_s and not stalled:
            return []
        if stalled or up.retries >= self.max_retries:
            self._upload = None
            seq = len(up.items)
            return [
                self._ack(up.peer, mav.MAV_MISSION_OPERATION_CANCELLED, up.mtype),
                *statustext(
                    mav.MAV_SEVERITY_ERROR,
                    f"{self._plans[up.mtype].name} upload timed out at item {seq} of {up.count}",
                    up.peer,
                ),
            ]
        up.retries += 1
        return [self._request_next(up, now_s)]

    def set_current(self, seq: int) -> list[Outgoing]:
        """The service moved to item `seq`: record it and announce MISSION_CURRENT."""
        if not 0 <= seq < max(len(self._mission), 1):
            raise ValueError(f"current seq {seq} outside mission of {len(self._mission)}")
        self._current = seq
        return [self.mission_current_msg(0.0)]

    def mission_current_msg(
        self, now_s: float, mission_state: int | None = None, mission_mode: int = 0
    ) -> Outgoing:
        """MISSION_CURRENT for streaming (broadcast). `total` excludes home, as the message spec
        says for autopilots that keep home in the mission; UINT16_MAX when there is no mission.
        `now_s` is unused today; it keeps the call shape of the other time-driven helpers."""
        del now_s
        has_items = len(self._mission) > 1
        total = len(self._mission) - 1 if has_items else NO_MISSION_TOTAL
        if mission_state is None:
            mission_state = mav.MISSION_STATE_UNKNOWN if has_items else mav.MISSION_STATE_NO_MISSION
        msg = mav.MAVLink_mission_current_message(self._current, total, mission_state, mission_mode)
        return Outgoing(msg, None)

    def item_reached_msg(self, seq: int) -> Outgoing:
        return Outgoing(mav.MAVLink_mission_item_reached_message(seq), None)

    # ---- upload ------------------------------------------------------------------------

    def _on_count(self, msg: Any, now_s: float) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=False):
            return []
        peer = source_of(msg)
        mtype = _mission_type(msg)
        count = int(msg.count)
        plan = self._plans.get(mtype)
        if plan is None:
            if mtype in _EMPTY_PLANS and count == 0:
                return [self._ack(peer, mav.MAV_MISSION_ACCEPTED, mtype)]
            return self._refuse(peer, mav.MAV_MISSION_UNSUPPORTED, _plan_unsupported(mtype), mtype)
        if self._upload is not None and self._upload.peer != peer:
            return self._refuse(
                peer, mav.MAV_MISSION_DENIED, f"{plan.name} upload refused: busy", mtype)
        # From the uploading peer, a new MISSION_COUNT restarts: clients do that on retry.
        self._upload = None
        if count == 0:
            return self._clear(peer, mtype)
        limit = self.max_items if plan.max_items is None else plan.max_items
        if count > limit:
            return self._refuse(
                peer, mav.MAV_MISSION_NO_SPACE, f"{plan.name} too long: {count} > {limit}", mtype)
        up = _Upload(peer=peer, count=count, mtype=mtype, next_resend_s=now_s,
                     last_progress_s=now_s)
        self._upload = up
        return [self._request_next(up, now_s)]

    def _on_item(self, msg: Any, now_s: float) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=False):
            return []
        peer = source_of(msg)
        mtype = _mission_type(msg)
        up = self._upload
        if mtype not in self._plans or (up is not None and up.peer == peer and mtype != up.mtype):
            # Not part of any transfer we run; an active upload's timer re-asks the right item.
            return []
        seq = int(msg.seq)
        if up is None or up.peer != peer:
            done = self._finished
            if (up is None and done and done.peer == peer and done.mtype == mtype
                    and seq == done.count - 1):
                return [self._ack(peer, done.result, mtype)]
            return self._refuse(peer, mav.MAV_MISSION_ERROR,
                                f"{self._plans[mtype].name} item {seq}: no upload", mtype)
        if up.pending is not None:
            return []  # the client repeats its last item while we decide: the ACK will come
        expected = len(up.items)
        if seq == expected - 1:
            return []  # duplicate of the item we have (we repeated a request); next is asked
        if seq != expected:
            return [self._request_next(up, now_s)]
        if up.legacy is None:
            up.legacy = msg.get_type() == "MISSION_ITEM"
        up.items.append(from_mavlink(msg))
        up.retries = 0
        up.last_progress_s = now_s
        if len(up.items) < up.count:
            return [self._request_next(up, now_s)]
        return self._finish(up)

    def _finish(self, up: _Upload) -> list[Outgoing]:
        self._upload = None
        store = self._plans[up.mtype]
        return self._decide(up, lambda: store.validate(list(up.items)))

    def _decide(self, up: _Upload, outcome: Callable[[], object]) -> list[Outgoing]:
        """Answer a complete upload with the validator's outcome (the plan, MissionRejected or
        a Pending still being worked out, which keeps the upload open until poll() sees it)."""
        items = up.items
        store = self._plans[up.mtype]
        mtype = up.mtype
        try:
            plan = outcome()
            if isinstance(plan, Pending):
                up.pending = plan
                self._upload = up  # still this client's: its repeats wait, others are busy
                return []
        except MissionRejected as rej:
            result = rej.result if rej.result != mav.MAV_MISSION_ACCEPTED else mav.MAV_MISSION_ERROR
            self._finished = _Finished(up.peer, up.count, result, mtype)
            return self._refuse(up.peer, result, store.rejected(rej.describe()), mtype)
        except Exception as exc:
            # A validator bug must not take the link down; the old plan stays active.
            log.exception("%s validator failed", store.name.lower())
            self.validator_errors += 1
            self._finished = _Finished(up.peer, up.count, mav.MAV_MISSION_ERROR, mtype)
            return self._refuse(up.peer, mav.MAV_MISSION_ERROR,
                                store.rejected(f"internal {type(exc).__name__}"), mtype)
        # Callback first: if the service fails to swap, our copy must keep matching its one.
        current = store.on_replace(list(items), plan)
        store.items = list(items)
        if mtype == _MISSION:
            if isinstance(current, int) and 0 <= current < len(items):
                self._current = current  # the service continues toward this item
            else:
                self._current = 1 if len(items) > 1 else 0
        self._finished = _Finished(up.peer, up.count, mav.MAV_MISSION_ACCEPTED, mtype)
        return [self._ack(up.peer, mav.MAV_MISSION_ACCEPTED, mtype)]

    def _request_next(self, up: _Upload, now_s: float) -> Outgoing:
        up.next_resend_s = now_s + self.item_timeout_s
        seq = len(up.items)
        ts, tc = up.peer
        if up.legacy:
            msg = mav.MAVLink_mission_request_message(ts, tc, seq, up.mtype)
        else:
            msg = mav.MAVLink_mission_request_int_message(ts, tc, seq, up.mtype)
        return Outgoing(msg, up.peer)

    def _on_ack(self, msg: Any, now_s: float) -> list[Outgoing]:
        up = self._upload
        if (
            up is not None
            and up.peer == source_of(msg)
            and _mission_type(msg) == up.mtype
            and int(msg.type) != mav.MAV_MISSION_ACCEPTED
            and is_for_us(msg, self.sysid, self.compid, allow_broadcast=False)
        ):
            # The spec makes any error ACK end the transfer; the old mission stays.
            self._upload = None
        # Anything else (e.g. the final ACK of a download) needs no answer.
        return []

    # ---- download ----------------------------------------------------------------------

    def _on_request_list(self, msg: Any, now_s: float) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=True):
            return []
        peer = source_of(msg)
        mtype = _mission_type(msg)
        if mtype in self._plans:
            count = len(self._plans[mtype].items)
        elif mtype in _EMPTY_PLANS:
            count = 0
        else:
            return self._refuse(peer, mav.MAV_MISSION_UNSUPPORTED, _plan_unsupported(mtype), mtype)
        return [Outgoing(mav.MAVLink_mission_count_message(*peer, count, mtype), peer)]

    def _on_request(self, msg: Any, now_s: float) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=True):
            return []
        peer = source_of(msg)
        mtype = _mission_type(msg)
        seq = int(msg.seq)
        if mtype not in self._plans and mtype not in _EMPTY_PLANS:
            return self._refuse(peer, mav.MAV_MISSION_UNSUPPORTED, _plan_unsupported(mtype), mtype)
        store = self._plans.get(mtype)
        if store is None or seq >= len(store.items):
            name = store.name if store is not None else "Mission"
            return self._refuse(
                peer, mav.MAV_MISSION_INVALID_SEQUENCE, f"{name} has no item {seq}", mtype
            )
        current = int(mtype == _MISSION and seq == self._current)
        item = replace(store.items[seq], seq=seq, current=current, mission_type=mtype)
        if msg.get_type() == "MISSION_REQUEST":
            return [Outgoing(to_mission_item(item, *peer), peer)]
        return [Outgoing(to_mission_item_int(item, *peer), peer)]

    # ---- clear / set current -----------------------------------------------------------

    def _on_clear_all(self, msg: Any, now_s: float) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=False):
            return []
        peer = source_of(msg)
        mtype = _mission_type(msg)
        if mtype not in self._plans and mtype in _EMPTY_PLANS:
            return [self._ack(peer, mav.MAV_MISSION_ACCEPTED, mtype)]
        if mtype not in self._plans and mtype != _ALL:
            return self._refuse(peer, mav.MAV_MISSION_UNSUPPORTED, _plan_unsupported(mtype), mtype)
        if self._upload is not None:
            if self._upload.peer != peer:
                name = self._plans[mtype].name if mtype in self._plans else "Mission"
                return self._refuse(
                    peer, mav.MAV_MISSION_DENIED, f"{name} clear refused: busy", mtype
                )
            self._upload = None
        return self._clear(peer, mtype)

    def _clear(self, peer: Peer, mtype: int) -> list[Outgoing]:
        """Clear one plan type, or every stored one for MAV_MISSION_TYPE_ALL (the mission
        first: if it refuses, nothing is cleared)."""
        for t in (list(self._plans) if mtype == _ALL else [mtype]):
            store = self._plans[t]
            if store.on_clear is not None:
                try:
                    store.on_clear()
                except MissionRejected as rej:
                    return self._refuse(
                        peer, rej.result, f"{store.name} clear refused: {rej.describe()}", mtype
                    )
            store.items = []
            if t == _MISSION:
                self._current = 0
        return [self._ack(peer, mav.MAV_MISSION_ACCEPTED, mtype)]

    def _on_set_current_msg(self, msg: Any, now_s: float) -> list[Outgoing]:
        if not is_for_us(msg, self.sysid, self.compid, allow_broadcast=False):
            return []
        seq = int(msg.seq)
        # The spec answers MISSION_SET_CURRENT by broadcast: MISSION_CURRENT on success, a
        # STATUSTEXT on failure (we add MISSION_CURRENT so GCS displays resync).
        if seq >= len(self._mission):
            why = f"Set current {seq}: mission has {len(self._mission)} items"
        elif self._on_set_current is not None and not self._on_set_current(seq):
            why = f"Set current {seq} refused"
        else:
            self._current = seq
            return [self.mission_current_msg(now_s)]
        return [*statustext(mav.MAV_SEVERITY_WARNING, why), self.mission_current_msg(now_s)]

    # ---- helpers -----------------------------------------------------------------------

    def _ack(self, peer: Peer, result: int, mtype: int = _MISSION) -> Outgoing:
        return Outgoing(mav.MAVLink_mission_ack_message(*peer, result, mtype), peer)

    def _refuse(self, peer: Peer, result: int, text: str, mtype: int = _MISSION) -> list[Outgoing]:
        severity = (
            mav.MAV_SEVERITY_WARNING if result == mav.MAV_MISSION_DENIED else mav.MAV_SEVERITY_ERROR
        )
        return [self._ack(peer, result, mtype), *statustext(severity, text, peer)]


def _mission_type(msg: Any) -> int:
    # MAVLink 1 frames carry no mission_type extension: pymavlink leaves 0 = MISSION.
    return int(getattr(msg, "mission_type", _MISSION))


def _plan_unsupported(mtype: int) -> str:
    names = {mav.MAV_MISSION_TYPE_FENCE: "fence", mav.MAV_MISSION_TYPE_RALLY: "rally"}
    return f"Plan type {names.get(mtype, mtype)} not supported"
