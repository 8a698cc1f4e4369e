"""The relays' shared constants and their background select-loop thread (`_Worker`)."""

from __future__ import annotations

import math
import socket
import threading
import time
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


