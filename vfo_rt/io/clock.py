"""One clock interface, injected everywhere, plus the fixed-rate loop's bookkeeping.

`WallClock` is the real thing (monotonic, sleep then spin for the last fraction of a millisecond);
`SimClock` is moved by hand, so unit tests and lock-step simulation run as fast as the CPU allows.
`Deadlines` keeps ticks on the t0 + k*T grid (no drift, no catch-up bursts) and `LoopStats` keeps
percentiles of the timing error over a fixed-size ring buffer.
"""

from __future__ import annotations

import math
import select
import time
from array import array
from collections import deque
from collections.abc import Sequence
from typing import Protocol

import numpy as np


class Clock(Protocol):
    def now(self) -> float:
        """Seconds, monotonic (arbitrary origin)."""
        ...

    def sleep_until(self, t_s: float) -> None: ...


class WallClock:
    """time.monotonic(). Sleeping to a deadline: OS sleep until spin_s before it (the scheduler
    may wake us late by ~50-100 us), then busy-wait the rest, which costs a little CPU per tick
    but makes the tick start precise."""

    def __init__(self, spin_s: float = 0.00015) -> None:
        self.spin_s = spin_s

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        now = time.monotonic
        coarse = t_s - self.spin_s - now()
        if coarse > 0:
            time.sleep(coarse)
        while now() < t_s:
            pass

    def wait_readable(self, fds: Sequence[int], t_s: float) -> list[int]:
        """Block in select() until t_s, returning early with the fds that became readable.

        No busy-wait here: a loop that needs a precise deadline follows with sleep_until(),
        which spins only its last spin_s. fds must be < FD_SETSIZE (the service has a handful).
        """
        timeout = max(t_s - time.monotonic(), 0.0)
        if not fds:
            time.sleep(timeout)
            return []
        ready, _, _ = select.select(fds, (), (), timeout)
        return ready


class SimClock:
    """Manual clock: sleep_until() jumps, so time only moves when the caller says so."""

    def __init__(self, t0_s: float = 0.0) -> None:
        self.t = t0_s

    def now(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        if t_s > self.t:  # never backwards: a deadline in the past returns at once, as for real
            self.t = t_s

    def wait_readable(self, fds: Sequence[int], t_s: float) -> list[int]:
        self.sleep_until(t_s)
        return []

    def advance(self, dt_s: float) -> None:
        self.t += dt_s

    def set(self, t_s: float) -> None:
        self.t = t_s


class Deadlines:
    """Deadlines t0 + k*T for a fixed-rate loop.

    Usage: sleep_until(next()), run the tick, after_tick(now()). Deadlines are computed from k by
    multiplication, never accumulated, so they cannot drift. When a tick ends past the following
    deadline, that deadline is missed: it counts one overrun and jumps to the first grid point
    still in the future (`skipped` counts the grid points jumped over), so a stall never turns
    into a burst of back-to-back catch-up ticks.
    """

    def __init__(self, period_s: float, t0_s: float) -> None:
        if not period_s > 0:
            raise ValueError("period_s must be > 0")
        self.period_s = period_s
        self.t0_s = t0_s
        self.k = 0
        self.overruns = 0
        self.skipped = 0
        # (when the late tick ended, how far past its following deadline) for the newest ones:
        # lets an overrun be matched with what else happened on the machine at that moment
        self.recent_overruns: deque[tuple[float, float]] = deque(maxlen=64)

    def next(self) -> float:
        return self.t0_s + self.k * self.period_s

    def resume(self, now_s: float) -> None:
        """Go on after a pause the caller chose (a loop run again): the next deadline is the
        first grid point after now_s, on the same grid (its phase kept), nothing counted."""
        T, t0 = self.period_s, self.t0_s
        k = max(self.k, math.floor((now_s - t0) / T) + 1)
        while t0 + k * T <= now_s:  # guard the float division at exact grid points
            k += 1
        self.k = k

    def reset_counts(self) -> None:
        """Overruns, skips and their log from now on only (a new window of figures)."""
        self.overruns = 0
        self.skipped = 0
        self.recent_overruns.clear()

    def after_tick(self, now_s: float) -> int:
        """Advance past the tick just run; returns how many grid points were skipped."""
        k = self.k + 1
        T, t0 = self.period_s, self.t0_s
        if now_s <= t0 + k * T:
            self.k = k
            return 0
        self.overruns += 1
        self.recent_overruns.append((now_s, now_s - (t0 + k * T)))
        k_new = max(k + 1, math.floor((now_s - t0) / T) + 1)
        while t0 + k_new * T <= now_s:  # guard the float division at exact grid points
            k_new += 1
        while k_new - 1 > k and t0 + (k_new - 1) * T > now_s:
            k_new -= 1
        skipped = k_new - k
        self.skipped += skipped
        self.k = k_new
        return skipped


def _rank(n: int, p: float) -> int:
    # Nearest-rank percentile: the smallest sample with at least p % of samples <= it.
    return min(n - 1, max(0, math.ceil(p / 100.0 * n) - 1))


class LoopStats:
    """Per-tick timing over the last `capacity` ticks (preallocated ring, no growth).

    record(err_s, tick_s): err = actual tick start - scheduled deadline (signed; percentiles use
    |err|), tick = time spent in the tick. Percentiles are nearest-rank (a real sample, no
    interpolation), computed on demand with numpy's O(n) partition.
    """

    PCTS = (50.0, 99.0, 99.9)

    def __init__(
        self, period_s: float, capacity: int = 100_000, deadlines: Deadlines | None = None
    ) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.period_s = period_s
        self.capacity = capacity
        self.deadlines = deadlines  # when given, summary() reports its overruns/skipped
        self._err = array("d", bytes(8 * capacity))
        self._tick = array("d", bytes(8 * capacity))
        self._i = 0
        self.count = 0  # ticks recorded since creation (the window holds min(count, capacity))

    def record(self, err_s: float, tick_s: float) -> None:
        i = self._i
        self._err[i] = err_s
        self._tick[i] = tick_s
        i += 1
        self._i = 0 if i == self.capacity else i
        self.count += 1

    def reset(self) -> None:
        """An empty window; the deadlines' overrun counts start again with it."""
        self._i = 0
        self.count = 0
        if self.deadlines is not None:
            self.deadlines.reset_counts()

    def _window(self, buf: array) -> np.ndarray:
        n = min(self.count, self.capacity)
        return np.frombuffer(buf, dtype=np.float64, count=n)

    @staticmethod
    def _pcts(values: np.ndarray) -> list[float]:
        n = len(values)
        if n == 0:
            return [0.0] * (len(LoopStats.PCTS) + 1)
        ranks = [_rank(n, p) for p in LoopStats.PCTS]
        part = np.partition(values, sorted({*ranks, n - 1}))  # a copy; the ring stays as is
        return [float(part[r]) for r in ranks] + [float(part[n - 1])]

    def late_counts(self, *thresholds_s: float) -> list[int]:
        """How many ticks in the window started later than each threshold."""
        err = self._window(self._err)
        return [int(np.count_nonzero(err > t)) for t in thresholds_s]

    def summary(self) -> dict[str, float | int]:
        """Seconds throughout. Keys: rate_hz, ticks, window, err_mean_s, err_p50_s, err_p99_s,
        err_p999_s, err_max_s, tick_p50_s, tick_p99_s, tick_p999_s, tick_max_s, overruns, skipped."""
        err = self._window(self._err)
        e50, e99, e999, emax = self._pcts(np.abs(err))
        t50, t99, t999, tmax = self._pcts(self._window(self._tick))
        d = self.deadlines
        return {
            "rate_hz": 1.0 / self.period_s,
            "ticks": self.count,
            "window": len(err),
            "err_mean_s": float(err.mean()) if len(err) else 0.0,
            "err_p50_s": e50,
            "err_p99_s": e99,
            "err_p999_s": e999,
            "err_max_s": emax,
            "tick_p50_s": t50,
            "tick_p99_s": t99,
            "tick_p999_s": t999,
            "tick_max_s": tmax,
            "overruns": d.overruns if d is not None else 0,
            "skipped": d.skipped if d is not None else 0,
        }

    def line(self) -> str:
        s = self.summary()

        def ms(key: str) -> str:
            return f"{s[key] * 1e3:.3g} ms"

        return (
            f"loop {s['rate_hz']:.4g} Hz: err p50 {ms('err_p50_s')} p99 {ms('err_p99_s')}"
            f" p99.9 {ms('err_p999_s')} max {ms('err_max_s')}, tick p50 {ms('tick_p50_s')}"
            f" p99 {ms('tick_p99_s')} max {ms('tick_max_s')}, overruns {s['overruns']}"
            f" (skipped {s['skipped']}), {s['ticks']} ticks"
        )
