"""Fault-injecting relays on loopback, for reliability tests of the service's links.

`UdpRelay` sits between a UDP client (e.g. a ground station) and a UDP server (the service's
udpin port) and, per direction, drops, duplicates, reorders and delays datagrams. MAVLink over
UDP carries whole frames per datagram, so each fault hits whole messages. Every decision comes
from a seeded `random.Random` per direction (four draws per datagram, always in the same
order), so the same traffic with the same seed meets the same faults.

`TcpRelay` forwards a TCP byte stream both ways (optionally delayed) and can `cut()` the link:
both sides are closed and new connections are accepted and closed at once for a while, then
accepted and relayed again.

Both run one background thread with a select loop that stops by itself after `lifetime_s`;
`stop()` (or leaving the `with` block) ends it and closes every socket. Only 127.0.0.1 is used.
"""

from __future__ import annotations

import heapq
import itertools
import math
import queue
import random
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

LOOPBACK = "127.0.0.1"
DEFAULT_LIFETIME_S = 3600.0  # a relay somebody forgot to stop still ends
_IDLE_WAIT_S = 0.02  # longest select() wait: stop requests are seen this fast
_REORDER_HOLD_S = 0.05  # a held-back datagram nobody overtakes goes out after this
_RX_BATCH = 256  # datagrams read per socket per loop pass
_TCP_CHUNK = 65536
_TCP_BACKLOG_CAP = 4 << 20  # bytes queued toward one side before we stop reading the other
_JOIN_S = 5.0

Address = tuple[str, int]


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


class _Worker:
    """The thread plumbing both relays share: start/stop, a wake-up pipe, a bounded life."""

    def __init__(self, name: str, lifetime_s: float) -> None:
        if not (math.isfinite(lifetime_s) and lifetime_s > 0):
            raise ValueError("lifetime_s must be > 0")
        self._lifetime_s = lifetime_s
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._started = False
        self._closed = False
        self.error: BaseException | None = None  # what ended the thread, if not a stop

    def start(self) -> Any:
        if self._closed:
            raise RuntimeError("relay already stopped")
        if not self._started:
            self._started = True
            self._thread.start()
        return self

    def stop(self) -> None:
        """End the thread and close every socket; safe to call more than once."""
        self._stop.set()
        self._wake()
        if self._started:
            self._thread.join(_JOIN_S)
        if not self._closed:
            self._closed = True
            self._close_sockets()
            self._wake_r.close()
            self._wake_w.close()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout_s: float) -> bool:
        """Wait for the thread to end by itself (its lifetime); True if it has."""
        if self._started:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def __enter__(self) -> Any:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass  # already closed, or the pipe is full: the loop wakes anyway

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass

    def _main(self) -> None:
        end = time.monotonic() + self._lifetime_s
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                self._step(now, min(_IDLE_WAIT_S, end - now))
        except BaseException as exc:  # noqa: BLE001 - recorded for the owner, thread ends
            self.error = exc

    def _step(self, now: float, max_wait_s: float) -> None:
        raise NotImplementedError

    def _close_sockets(self) -> None:
        raise NotImplementedError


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


# ---------------------------------------------------------------------------------------------
@dataclass(slots=True)
class TcpCounters:
    accepted: int = 0  # client connections relayed to the target
    refused: int = 0  # accepted and closed at once because the link was cut
    connect_failures: int = 0  # the target refused the relay's own connection
    cuts: int = 0
    closed: int = 0  # relayed connections ended (either side, or a cut)
    bytes_to_target: int = 0
    bytes_to_client: int = 0


@dataclass(slots=True)
class _Pipe:
    src: socket.socket
    dst: socket.socket
    counter: str
    chunks: deque[tuple[float, bytes]] = field(default_factory=deque)
    queued: int = 0
    last_due: float = 0.0


@dataclass(slots=True)
class _Pair:
    client: socket.socket
    upstream: socket.socket
    to_target: _Pipe
    to_client: _Pipe

    def close(self) -> None:
        for s in (self.client, self.upstream):
            try:
                s.close()
            except OSError:
                pass


class TcpRelay(_Worker):
    """client <-> relay:listen_port <-> target over TCP; `cut(duration_s)` breaks the link."""

    def __init__(
        self,
        listen_port: int,
        target: Address,
        *,
        seed: int,
        delay_s: float = 0.0,
        jitter_s: float = 0.0,
        connect_timeout_s: float = 2.0,
        lifetime_s: float = DEFAULT_LIFETIME_S,
    ) -> None:
        FaultSpec(delay_s=delay_s, jitter_s=jitter_s)  # validates
        super().__init__(f"TcpRelay:{listen_port}->{target[1]}", lifetime_s)
        self.target: Address = (target[0], int(target[1]))
        self.delay_s = delay_s
        self.jitter_s = jitter_s
        self.connect_timeout_s = connect_timeout_s
        self.counters = TcpCounters()
        self._rng = random.Random(f"{seed}/tcp")
        self._pairs: list[_Pair] = []
        self._cut_until = 0.0
        self._requests: queue.SimpleQueue[tuple[float, threading.Event]] = queue.SimpleQueue()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((LOOPBACK, listen_port))
            self._listener.listen(8)
        except OSError:
            self._listener.close()
            self._wake_r.close()
            self._wake_w.close()
            raise
        self._listener.setblocking(False)
        self.port: int = self._listener.getsockname()[1]

    # ---- public ----------------------------------------------------------------------
    @property
    def connections(self) -> int:
        """Relayed connections open now."""
        return len(self._pairs)

    @property
    def cut_active(self) -> bool:
        return time.monotonic() < self._cut_until

    def cut(self, duration_s: float, timeout_s: float = 2.0) -> None:
        """Close both sides of every relayed connection now and turn new ones away for
        `duration_s`; returns once the relay thread has done the closing."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError("duration_s must be finite and >= 0")
        if not self.alive:
            raise RuntimeError("relay not running")
        done = threading.Event()
        self._requests.put((duration_s, done))
        self._wake()
        if not done.wait(timeout_s):
            raise TimeoutError("relay thread did not carry out the cut")

    def wait_connections(self, n: int = 1, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if len(self._pairs) >= n:
                return True
            time.sleep(0.01)
        return len(self._pairs) >= n

    # ---- thread ----------------------------------------------------------------------
    def _step(self, now: float, max_wait_s: float) -> None:
        while True:
            try:
                duration, done = self._requests.get_nowait()
            except queue.Empty:
                break
            self._close_all()
            self._cut_until = time.monotonic() + duration
            self.counters.cuts += 1
            done.set()
        rlist: list[socket.socket] = [self._listener, self._wake_r]
        wlist: list[socket.socket] = []
        wait = max_wait_s
        for p in self._pairs:
            for pipe in (p.to_target, p.to_client):
                if pipe.queued < _TCP_BACKLOG_CAP:
                    rlist.append(pipe.src)
                if pipe.chunks:
                    due = pipe.chunks[0][0]
                    if due <= now:
                        wlist.append(pipe.dst)
                    else:
                        wait = min(wait, due - now)
        try:
            readable, writable, _ = select.select(rlist, wlist, [], max(wait, 0.0))
        except (OSError, ValueError):
            if self._stop.is_set():
                return
            raise
        now = time.monotonic()
        if self._wake_r in readable:
            self._drain_wake()
        if self._listener in readable:
            self._accept(now)
        ready = set(readable) | set(writable)
        for p in list(self._pairs):
            if not self._service_pair(p, ready, now):
                self._drop_pair(p)

    def _accept(self, now: float) -> None:
        for _ in range(16):
            try:
                s, _addr = self._listener.accept()
            except BlockingIOError:
                return
            except OSError:
                return
            if now < self._cut_until:
                self.counters.refused += 1  # counted first: the client may look at once
                s.close()
                continue
            try:
                up = socket.create_connection(self.target, timeout=self.connect_timeout_s)
            except OSError:
                self.counters.connect_failures += 1
                s.close()
                continue
            for sock in (s, up):
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._pairs.append(
                _Pair(s, up, _Pipe(s, up, "bytes_to_target"), _Pipe(up, s, "bytes_to_client"))
            )
            self.counters.accepted += 1

    def _service_pair(self, p: _Pair, ready: set[socket.socket], now: float) -> bool:
        """Move bytes for one pair; False when it has ended."""
        for pipe in (p.to_target, p.to_client):
            if pipe.src in ready and pipe.queued < _TCP_BACKLOG_CAP:
                try:
                    data = pipe.src.recv(_TCP_CHUNK)
                except (BlockingIOError, InterruptedError):
                    data = None
                except OSError:
                    return False
                if data is not None:
                    if not data:
                        return False  # orderly close by that side: end the relayed link
                    due = now + self.delay_s
                    if self.jitter_s:
                        due += (2.0 * self._rng.random() - 1.0) * self.jitter_s
                    due = max(due, now, pipe.last_due)  # a byte stream keeps its order
                    pipe.last_due = due
                    pipe.chunks.append((due, data))
                    pipe.queued += len(data)
        for pipe in (p.to_target, p.to_client):
            if not self._flush(pipe, time.monotonic()):
                return False
        return True

    def _flush(self, pipe: _Pipe, now: float) -> bool:
        while pipe.chunks and pipe.chunks[0][0] <= now:
            due, data = pipe.chunks[0]
            try:
                n = pipe.dst.send(data)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            setattr(self.counters, pipe.counter, getattr(self.counters, pipe.counter) + n)
            pipe.queued -= n
            if n < len(data):
                pipe.chunks[0] = (due, data[n:])
                return True
            pipe.chunks.popleft()
        return True

    def _drop_pair(self, p: _Pair) -> None:
        if p in self._pairs:
            self.counters.closed += 1
            self._pairs.remove(p)
        p.close()

    def _close_all(self) -> None:
        for p in list(self._pairs):
            self._drop_pair(p)

    def _close_sockets(self) -> None:
        self._close_all()
        self._listener.close()
