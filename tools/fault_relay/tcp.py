"""`TcpRelay`: a TCP byte stream relayed both ways, with `cut()`; see tools/fault_relay/__init__.py."""

from __future__ import annotations

import math
import queue
import random
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from tools.fault_relay.udp import FaultSpec
from tools.fault_relay.worker import (
    _TCP_BACKLOG_CAP,
    _TCP_CHUNK,
    DEFAULT_LIFETIME_S,
    LOOPBACK,
    Address,
    _Worker,
)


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
