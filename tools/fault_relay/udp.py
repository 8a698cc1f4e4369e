"""`UdpRelay` and its per-direction faults (`FaultSpec`); see tools/fault_relay/__init__.py."""

from __future__ import annotations

import heapq
import itertools
import math
import random
import select
import socket
import time
from dataclasses import dataclass
from typing import Any

from tools.fault_relay.worker import (
    _REORDER_HOLD_S,
    _RX_BATCH,
    DEFAULT_LIFETIME_S,
    LOOPBACK,
    Address,
    _Worker,
)


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """Faults for one direction. Probabilities are per datagram; a datagram is dropped, or
    else delivered (delay_s +- uniform jitter_s later), possibly twice (dup), possibly held
    back until the next datagram of the same direction has gone out (reorder)."""

    drop: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop", "dup", "reorder"):
            p = getattr(self, name)
            if not (isinstance(p, int | float) and 0.0 <= p <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


@dataclass(slots=True)
class RelayCounters:
    """Per direction. received = forwarded + dropped + undeliverable + still queued;
    duplicated counts the extra copies (sent in addition to `forwarded`)."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0  # datagrams that were overtaken by a later one
    undeliverable: int = 0  # toward a client not known yet, or a send error


@dataclass(slots=True)
class _Held:
    due: float
    data: bytes
    dup: bool


class _Direction:
    def __init__(self, name: str, spec: FaultSpec, seed: int) -> None:
        self.name = name
        self.spec = spec
        # A string seed is hashed deterministically (not with the per-process str hash).
        self.rng = random.Random(f"{seed}/{name}")
        self.counters = RelayCounters()
        self.held: _Held | None = None



class UdpRelay(_Worker):
    """client <-> relay:listen_port <-> target, with faults per direction.

    `to_target` / `to_client` override the shared drop/dup/reorder/delay/jitter settings for
    one direction. Replies from the target go to the client address heard from last.
    """

    def __init__(
        self,
        listen_port: int,
        target: Address,
        *,
        seed: int,
        drop: float = 0.0,
        dup: float = 0.0,
        reorder: float = 0.0,
        delay_s: float = 0.0,
        jitter_s: float = 0.0,
        to_target: FaultSpec | None = None,
        to_client: FaultSpec | None = None,
        lifetime_s: float = DEFAULT_LIFETIME_S,
    ) -> None:
        both = FaultSpec(drop, dup, reorder, delay_s, jitter_s)
        super().__init__(f"UdpRelay:{listen_port}->{target[1]}", lifetime_s)
        self.target: Address = (target[0], int(target[1]))
        self._c2t = _Direction("c2t", to_target or both, seed)
        self._t2c = _Direction("t2c", to_client or both, seed)
        self._queue: list[tuple[float, int, int, bytes, bool]] = []  # due, order, dir, data, orig
        self._order = itertools.count()
        self.client: Address | None = None
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._listen.bind((LOOPBACK, listen_port))
            self._up.bind((LOOPBACK, 0))
        except OSError:
            self._listen.close()
            self._up.close()
            self._wake_r.close()
            self._wake_w.close()
            raise
        self._listen.setblocking(False)
        self._up.setblocking(False)
        self.port: int = self._listen.getsockname()[1]
        self.upstream_port: int = self._up.getsockname()[1]

    # ---- public ----------------------------------------------------------------------
    @property
    def to_target(self) -> RelayCounters:
        return self._c2t.counters

    @property
    def to_client(self) -> RelayCounters:
        return self._t2c.counters

    @property
    def counters(self) -> dict[str, RelayCounters]:
        return {"to_target": self._c2t.counters, "to_client": self._t2c.counters}

    # ---- thread ----------------------------------------------------------------------
    def _step(self, now: float, max_wait_s: float) -> None:
        wait = max_wait_s
        if self._queue:
            wait = min(wait, self._queue[0][0] - now)
        for d in (self._c2t, self._t2c):
            if d.held is not None:
                wait = min(wait, d.held.due + _REORDER_HOLD_S - now)
        try:
            ready, _, _ = select.select(
                [self._listen, self._up, self._wake_r], [], [], max(wait, 0.0)
            )
        except (OSError, ValueError):
            if self._stop.is_set():
                return
            raise
        now = time.monotonic()
        if self._wake_r in ready:
            self._drain_wake()
        if self._listen in ready:
            for data, addr in self._recv_all(self._listen):
                self.client = (addr[0], addr[1])
                self._arrive(self._c2t, 0, data, now)
        if self._up in ready:
            for data, addr in self._recv_all(self._up):
                if (addr[0], addr[1]) == self.target:
                    self._arrive(self._t2c, 1, data, now)
        self._release_held(now)
        self._send_due(time.monotonic())

    @staticmethod
    def _recv_all(sock: socket.socket) -> list[tuple[bytes, Any]]:
        out = []
        for _ in range(_RX_BATCH):
            try:
                out.append(sock.recvfrom(65536))
            except BlockingIOError:
                break
            except OSError:
                continue  # ICMP errors reported on a later recv: nothing to deliver
        return out

    def _push(self, due: float, which: int, data: bytes, original: bool) -> None:
        heapq.heappush(self._queue, (due, next(self._order), which, data, original))

    def _arrive(self, d: _Direction, which: int, data: bytes, now: float) -> None:
        spec, rng, c = d.spec, d.rng, d.counters
        c.received += 1
        # Always four draws, so one datagram's fate never shifts the next one's draws.
        r_drop, r_dup, r_reorder, r_jitter = rng.random(), rng.random(), rng.random(), rng.random()
        if r_drop < spec.drop:
            c.dropped += 1
            return
        due = max(now, now + spec.delay_s + (2.0 * r_jitter - 1.0) * spec.jitter_s)
        dup = r_dup < spec.dup
        held = d.held
        if held is not None:
            # This datagram overtakes the held one, which follows right behind it.
            d.held = None
            self._push(due, which, data, True)
            if dup:
                self._push(due, which, data, False)
            self._push(max(due, held.due), which, held.data, True)
            if held.dup:
                self._push(max(due, held.due), which, held.data, False)
            c.reordered += 1
            return
        if r_reorder < spec.reorder:
            d.held = _Held(due, data, dup)
            return
        self._push(due, which, data, True)
        if dup:
            self._push(due, which, data, False)

    def _release_held(self, now: float) -> None:
        for which, d in enumerate((self._c2t, self._t2c)):
            h = d.held
            if h is not None and now >= h.due + _REORDER_HOLD_S:
                d.held = None  # nobody overtook it: plain (late) delivery
                self._push(now, which, h.data, True)
                if h.dup:
                    self._push(now, which, h.data, False)

    def _send_due(self, now: float) -> None:
        q = self._queue
        while q and q[0][0] <= now:
            _due, _order, which, data, original = heapq.heappop(q)
            d = self._c2t if which == 0 else self._t2c
            if which == 0:
                sock, addr = self._up, self.target
            else:
                sock, addr = self._listen, self.client
            ok = False
            if addr is not None:
                try:
                    sock.sendto(data, addr)
                    ok = True
                except OSError:
                    ok = False  # buffer full or ICMP refusal: lost, as on a radio link
            if not ok:
                d.counters.undeliverable += 1
            elif original:
                d.counters.forwarded += 1
            else:
                d.counters.duplicated += 1

    def _close_sockets(self) -> None:
        self._listen.close()
        self._up.close()
