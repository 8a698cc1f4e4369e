"""The service's run loops.

Wall clock: ticks on deadlines t0 + k*T of the monotonic clock (no drift; an overrun skips to
the next grid point, never a burst of catch-up ticks). Between deadlines the loop waits in
select() on the links and handles what arrives at once, except the firmware's when the
kernel stamps its reads (the tick reads it, with the time it came). With phase lock on, the
grid is placed `lead_s` after odometry arrivals, so each tick acts on a sample that is a
fraction of a millisecond old instead of up to a whole period. The last stretch before a
deadline is spun, as long as this machine's wake-up latency needs (WakeMargin). The loop's
thread runs with the scheduler's shortest slice (sched_slice), so that its wake-up preempts
another task holding the CPU instead of waiting for that task's slice to end.

Vehicle clock: one tick per new odometry sample at the firmware's time stamp (real time,
sped up or lockstep); ground-station jobs keep running on the wall clock when odometry stops.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections import deque
from collections.abc import Collection, Iterator
from contextlib import contextmanager, nullcontext
from typing import Any, Protocol

from vfo_rt.io import sched_slice
from vfo_rt.io.clock import Clock, Deadlines, LoopStats
from vfo_rt.io.gc_freeze import start_up_objects_frozen

log = logging.getLogger("vfo_rt.service.loop")


class _Firmware(Protocol):
    @property
    def odom_seq(self) -> int: ...  # counts new samples
    @property
    def odom(self) -> Any: ...  # the newest sample (t_s: firmware time, wall_s: arrival) or None


class _Counters(Protocol):
    ticks: int
    exceptions: int


class Host(Protocol):
    """What a loop drives (the service)."""

    @property
    def wall(self) -> Clock: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def counters(self) -> _Counters: ...
    @property
    def fw(self) -> _Firmware: ...

    def fds(self) -> list[int]: ...
    def stamped_fd(self) -> int | None: ...  # a link whose reads carry arrival times
    def read_links(self, wall_s: float, ready: Collection[int] | None = None) -> bool: ...
    def step(self, loop_s: float, wall_s: float, loop_jobs: bool = True,
             read: bool = False, waited: bool = False) -> None: ...
    # step(read=True); waited: the other links have been read as their data came
    def tick(self, loop_s: float, wall_s: float, waited: bool = False) -> None: ...


# While the planning thread predicts a mission, the loop's thread gets the GIL back within
# this long of asking for it (CPython's default is 5 ms; the prediction gives it up then).
GIL_SWITCH_S = 0.0001
SPIN_MARGIN_S = 0.00015  # at most this last stretch before a deadline is spun, not slept
VEHICLE_POLL_S = 0.01  # vehicle clock: how long to wait for a sample before wall-time work
WALL_JOBS_S = 0.02  # vehicle clock, no samples: ground-station jobs at least this often
PHASE_CHECK_TICKS = 10  # the phase lock's estimate is looked at every this many ticks


class WakeMargin:
    """How long before a deadline the loop stops sleeping and spins instead: a running estimate
    of this machine's wake-up latency (quantile `p` of how late timed waits return, tracked by
    steps of `step_s`, O(1) per wait), plus `guard_s`, within [min_s, max_s].

    Every microsecond spun is a microsecond of CPU; every wake-up later than the deadline is
    a late tick. A fixed margin is sized for the worst machine; this one follows the one it is
    on (on a 2-vCPU VM, waits return 90-120 us late; a bare-metal board wakes sooner)."""

    def __init__(self, max_s: float = SPIN_MARGIN_S, min_s: float = 0.00003,
                 guard_s: float = 0.00001, p: float = 0.75, step_s: float = 0.000002) -> None:
        self.max_s, self.min_s, self.guard_s = max_s, min_s, guard_s
        self.up_s, self.down_s = step_s * p, step_s * (1.0 - p)
        self.latency_s = max_s - guard_s  # the estimate; starts at the fixed margin's
        self.margin_s = max_s

    def woke(self, late_s: float) -> None:
        """A timed wait (not one ended by data) returned late_s after the time asked."""
        q = self.latency_s
        q = q + self.up_s if late_s > q else q - self.down_s
        self.latency_s = q
        m = q + self.guard_s
        self.margin_s = self.max_s if m > self.max_s else (self.min_s if m < self.min_s else m)


class PhaseLock:
    """Estimates where odometry samples arrive within the tick period, and says how far to
    move the deadline grid so ticks fall `lead_s` after them.

    The phase is a circular mean of (arrival - t0) mod T over a window of samples; when the
    arrivals do not cluster at one phase (odometry at another rate than the loop, or heavy
    jitter) it proposes nothing."""

    def __init__(self, period_s: float, lead_s: float = 0.001, window: int = 50,
                 min_shift_s: float = 0.00025) -> None:
        self.period_s = period_s
        self.lead_s = lead_s
        self.window = window
        self.min_shift_s = min_shift_s
        self._sin: deque[float] = deque(maxlen=window)
        self._cos: deque[float] = deque(maxlen=window)

    def arrival(self, t_s: float, t0_s: float) -> None:
        a = 2.0 * math.pi * ((t_s - t0_s) % self.period_s) / self.period_s
        self._sin.append(math.sin(a))
        self._cos.append(math.cos(a))

    def correction(self) -> float | None:
        """Seconds to add to t0 (in (-T/2, T/2]), or None: not enough evidence / no change."""
        n = len(self._sin)
        if n < self.window:
            return None
        s, c = sum(self._sin) / n, sum(self._cos) / n
        if math.hypot(s, c) < 0.9:  # arrivals spread over the period: no single phase
            return None
        phase = (math.atan2(s, c) / (2.0 * math.pi)) * self.period_s
        delta = math.remainder(phase + self.lead_s, self.period_s)
        if abs(delta) < self.min_shift_s:
            return None
        self._sin.clear()  # samples were measured against the old grid
        self._cos.clear()
        return delta


@contextmanager
def _gil_switch(interval_s: float) -> Iterator[None]:
    """sys.setswitchinterval(interval_s) while inside; the previous one after."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(min(before, interval_s))
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def _shift_grid(dl: Deadlines, delta: float, now: float) -> None:
    """Move the grid by delta; never so that the next deadline is already past."""
    if dl.next() + delta < now + SPIN_MARGIN_S:
        delta += dl.period_s
    dl.t0_s += delta


class Loop:
    """Runs a Host; owns its deadline grid, its phase lock and its timing figures (`stats`).

    A tick is host.step(): on the wall clock through host.tick() (which reads what is left
    first), on the vehicle clock after the read that brought a new sample."""

    def __init__(self, host: Host, phase_lock: bool = True, short_slice: bool = True) -> None:
        self.host = host
        self.use_phase_lock = phase_lock
        self.use_short_slice = short_slice  # wall clock: see vfo_rt.io.sched_slice
        self.stats = LoopStats(1.0 / host.rate_hz)
        self.deadlines: Deadlines | None = None  # the wall-clock grid, once running
        self.phase_lock: PhaseLock | None = None
        self.wake: WakeMargin | None = None  # the wall-clock loop's spin margin, once running
        self._collected = False  # the first run collects before freezing; later ones need not

    def run(self, vehicle_clock: bool, stop: Any = None, max_ticks: int | None = None) -> None:
        # Collected once: a run() that follows another keeps the grid's phase (~10 ms otherwise)
        first, self._collected = not self._collected, True
        with start_up_objects_frozen(collect=first), _gil_switch(GIL_SWITCH_S):
            if vehicle_clock:
                self.run_vehicle_clock(stop, max_ticks)
            else:
                # woken on time even when another task holds the CPU (sched_slice)
                with sched_slice.short_slice() if self.use_short_slice else nullcontext():
                    self.run_wall(stop, max_ticks)

    def _stopped(self, stop: Any, max_ticks: int | None, left: int | None = None) -> bool:
        """stop set, or the host's tick count at max_ticks; `left`: ticks this run may still
        run, so a host whose tick fails before it counts cannot keep the run going forever."""
        return (stop is not None and stop.is_set()) or (
            max_ticks is not None and self.host.counters.ticks >= max_ticks) or (
            left is not None and left <= 0)

    def run_wall(self, stop: Any = None, max_ticks: int | None = None) -> None:
        svc = self.host
        wall = svc.wall
        T = 1.0 / svc.rate_hz
        dl = self.deadlines
        if dl is not None and dl.period_s == T:
            # A run after another goes on where it left: the same grid (the phase lock moved
            # it to the firmware's samples), what the lock and the spin margin have learnt.
            dl.resume(wall.now())
            lock = self.phase_lock
            wake = self.wake or WakeMargin()
        else:
            dl = self.deadlines = Deadlines(T, wall.now())
            lock = self.phase_lock = PhaseLock(T) if self.use_phase_lock else None
            wake = WakeMargin()
        self.wake = wake
        self.stats.deadlines = dl
        waitable = hasattr(wall, "wait_readable")
        check_in = PHASE_CHECK_TICKS
        left = None if max_ticks is None else max_ticks - svc.counters.ticks
        while not self._stopped(stop, max_ticks, left):
            target = dl.next()
            until = target - wake.margin_s  # sleep until here, spin the rest
            # The firmware's samples wake the loop only where their arrival time is known no
            # other way; where the kernel stamps it, the tick reads them (one wake-up fewer).
            stamped = svc.stamped_fd()
            waited = False  # the loop waited on the links but the stamped one
            while True:  # wait for the deadline, reading what arrives meanwhile
                now = wall.now()
                if now >= until:
                    break
                fds = svc.fds()
                if stamped is not None:
                    fds = [fd for fd in fds if fd != stamped]
                if fds and waitable:
                    waited = stamped is not None
                    ready = wall.wait_readable(fds, until)  # type: ignore[attr-defined]
                    if ready:
                        if svc.read_links(wall.now(), ready) and lock is not None:
                            lock.arrival(svc.fw.odom.wall_s, dl.t0_s)
                    else:
                        wake.woke(wall.now() - until)
                else:
                    wall.sleep_until(until)  # spins to `until` itself: no latency to learn
            wall.sleep_until(target)
            start = wall.now()
            seq = svc.fw.odom_seq
            if left is not None:
                left -= 1
            try:
                svc.tick(start, start, waited)
            except Exception:
                svc.counters.exceptions += 1
                log.exception("tick failed")
            end = wall.now()
            self.stats.record(start - target, end - start)
            dl.after_tick(end)
            if lock is not None and svc.fw.odom_seq != seq and stamped is not None:
                lock.arrival(svc.fw.odom.wall_s, dl.t0_s)  # read by the tick, stamped on arrival
            check_in -= 1
            if lock is not None and check_in <= 0:  # the estimate moves slowly: not every tick
                check_in = PHASE_CHECK_TICKS
                if (delta := lock.correction()) is not None:
                    _shift_grid(dl, delta, wall.now())

    def run_vehicle_clock(self, stop: Any = None, max_ticks: int | None = None) -> None:
        svc = self.host
        wall = svc.wall
        last_seq = svc.fw.odom_seq
        last_wall_jobs = 0.0
        waitable = hasattr(wall, "wait_readable")
        left = None if max_ticks is None else max_ticks - svc.counters.ticks
        while not self._stopped(stop, max_ticks, left):
            fds = svc.fds()
            ready = None
            if fds and waitable:
                ready = wall.wait_readable(fds, wall.now() + VEHICLE_POLL_S)  # type: ignore[attr-defined]
            else:
                wall.sleep_until(wall.now() + 0.001)
            now = wall.now()
            try:
                svc.read_links(now, ready or None)  # none ready (a timeout): read every link
                if svc.fw.odom_seq != last_seq:
                    last_seq = svc.fw.odom_seq
                    if left is not None:
                        left -= 1
                    t0 = time.perf_counter()
                    svc.step(svc.fw.odom.t_s, now)
                    self.stats.record(0.0, time.perf_counter() - t0)
                    last_wall_jobs = now
                elif now - last_wall_jobs > WALL_JOBS_S:
                    last_wall_jobs = now
                    svc.step(math.nan, now, loop_jobs=False)
            except Exception:
                svc.counters.exceptions += 1
                log.exception("tick failed")
