"""The wall-clock loop's phase lock and spin margin, as arithmetic (no clock, no sockets)."""

from __future__ import annotations

import math
import random

import pytest

from vfo_rt.io.clock import Deadlines
from vfo_rt.service.loop import PhaseLock, _shift_grid


def test_grid_moves_just_after_the_arrivals():
    T, lead = 0.02, 0.001
    lock = PhaseLock(T, lead_s=lead, window=50)
    t0 = 100.0
    rnd = random.Random(1)
    for k in range(50):  # samples arrive 13 ms into each period, +-0.2 ms jitter
        lock.arrival(t0 + k * T + 0.013 + rnd.uniform(-2e-4, 2e-4), t0)
    delta = lock.correction()
    assert math.remainder(delta - 0.014, T) == pytest.approx(0.0, abs=2e-4)  # same grid mod T
    # after moving, arrivals sit `lead` before each deadline
    new_t0 = t0 + delta
    assert math.remainder(t0 + 0.013 - new_t0, T) == pytest.approx(-lead, abs=2e-4)
    assert lock.correction() is None  # the window restarts after a shift


def test_phase_across_the_period_boundary():
    T = 0.01
    lock = PhaseLock(T, lead_s=0.001, window=20)
    for k in range(20):  # arrivals straddle the grid point: +-0.1 ms around 0
        lock.arrival(k * T + (1e-4 if k % 2 else -1e-4), 0.0)
    assert lock.correction() == pytest.approx(0.001, abs=1e-5)


def test_spread_arrivals_propose_nothing():
    T = 0.01
    lock = PhaseLock(T, window=40)
    for k in range(40):  # odometry at twice the loop rate: two opposite phases
        lock.arrival(k * T / 2, 0.0)
    assert lock.correction() is None


def test_small_error_is_left_alone():
    T = 0.01
    lock = PhaseLock(T, lead_s=0.001, window=10)
    for k in range(10):
        lock.arrival(k * T - 0.00095, 0.0)  # already ~1 ms before the deadline
    assert lock.correction() is None


def test_shift_never_puts_the_next_deadline_in_the_past():
    dl = Deadlines(0.02, 0.0)
    dl.k = 10  # next deadline at 0.2 s
    _shift_grid(dl, -0.015, now=0.19)  # would be 0.185 < now: wait one more period instead
    assert dl.next() == pytest.approx(0.205) and dl.next() > 0.19
    _shift_grid(dl, 0.004, now=0.19)
    assert dl.next() == pytest.approx(0.209)


def _lates_us(n: int, seed: int = 17) -> list[float]:
    """Wake-up latencies like a 2-vCPU VM's: 85-125 us, every 50th one 300 us."""
    rng = random.Random(seed)
    return [300.0 if k % 50 == 49 else rng.uniform(85.0, 125.0) for k in range(n)]


def test_wake_margin_follows_the_machines_latency_quantile():
    from vfo_rt.service.loop import WakeMargin

    w = WakeMargin(max_s=150e-6, min_s=30e-6, guard_s=10e-6, p=0.75, step_s=2e-6)
    lates = _lates_us(4000)
    for late in lates:
        w.woke(late * 1e-6)
    tail = sorted(lates[-1000:])
    p75 = tail[749]
    assert abs(w.latency_s * 1e6 - p75) < 6.0, (w.latency_s, p75)
    assert w.margin_s == pytest.approx(w.latency_s + 10e-6)
    # wakes past the deadline: at most 1 - p of them (here the 300 us ones, 2 %); and the
    # spin is shorter than the fixed margin's by most of the distance from its p75 to 150 us
    late_share = sum(1 for x in lates[-1000:] if x * 1e-6 > w.margin_s) / 1000
    assert late_share <= 0.25
    assert w.margin_s < 130e-6


def test_wake_margin_stays_within_its_bounds_and_recovers():
    from vfo_rt.service.loop import WakeMargin

    w = WakeMargin(max_s=150e-6, min_s=30e-6, guard_s=10e-6, p=0.75, step_s=2e-6)
    assert w.margin_s == 150e-6  # before any evidence: the fixed margin
    for _ in range(2000):
        w.woke(0.0)  # a clock that wakes exactly on time (SimClock)
    assert w.margin_s == 30e-6
    for _ in range(400):
        w.woke(5e-3)  # the machine got slow: back to the cap, never beyond
    assert w.margin_s == 150e-6


def test_the_loop_runs_with_start_up_objects_frozen_and_hands_them_back():
    import gc

    from tests.unit.loop_host import FakeHost
    from vfo_rt.service.loop import Loop

    seen: list[int] = []
    assert gc.get_freeze_count() == 0
    Loop(FakeHost(lambda h, t: seen.append(gc.get_freeze_count())), phase_lock=False).run(
        False, max_ticks=3)
    assert len(seen) == 3 and min(seen) > 0
    assert gc.get_freeze_count() == 0


@pytest.mark.parametrize("vehicle_clock", [False, True])
def test_the_loop_takes_the_gil_back_quickly_while_it_runs_and_restores_the_interval(
        vehicle_clock: bool):
    """A planning thread predicting a mission gives the GIL up within GIL_SWITCH_S of the
    loop asking for it, not CPython's 5 ms; the interpreter's own setting is back after."""
    import sys

    from tests.unit.loop_host import FakeHost
    from vfo_rt.service.loop import GIL_SWITCH_S, Loop

    seen: list[float] = []
    before = sys.getswitchinterval()
    assert before > GIL_SWITCH_S
    host = FakeHost(lambda h, t: seen.append(sys.getswitchinterval()),
                    lambda h, read: seen.append(sys.getswitchinterval()))
    Loop(host, phase_lock=False).run(vehicle_clock, max_ticks=3)
    assert seen and seen == pytest.approx([GIL_SWITCH_S] * len(seen))
    assert sys.getswitchinterval() == before


@pytest.mark.parametrize("vehicle_clock", [False, True])
def test_a_run_for_n_ticks_ends_when_every_tick_fails_before_it_counts(vehicle_clock: bool):
    """run(max_ticks=k) stops after the ticks it ran, whether or not the host counted them
    (a tick that raises before its count used to keep the run going for ever)."""
    from types import SimpleNamespace

    from tests.unit.loop_host import FakeHost
    from vfo_rt.service.loop import Loop

    class Failing(FakeHost):
        def read_links(self, wall_s, ready=None):  # a new sample every read (vehicle clock)
            self.fw.odom_seq += 1
            self.fw.odom = SimpleNamespace(t_s=wall_s, wall_s=wall_s)
            return True

        def step(self, loop_s, wall_s, loop_jobs=True, read=False, waited=False):
            raise RuntimeError("fails before it counts")

    import threading

    host = Failing()
    stop = threading.Event()  # ends a run that would not end by itself, so the test fails
    run = threading.Thread(target=Loop(host, phase_lock=False).run,
                           args=(vehicle_clock, stop, host.counters.ticks + 3))
    run.start()
    run.join(10.0)
    ended = not run.is_alive()
    stop.set()
    run.join()
    assert ended, "the run went on past its ticks"
    assert host.counters.exceptions == 3 and host.counters.ticks == 0


def test_a_second_run_keeps_the_grid_the_phase_lock_and_the_spin_margin():
    """run() again (as a caller running in slices does) goes on where the last one stopped:
    the grid the phase lock moved onto the firmware's samples, and what it and the spin
    margin learnt, are kept; the pause between the runs is not an overrun."""
    from types import SimpleNamespace

    from tests.unit.loop_host import FakeHost
    from vfo_rt.service.loop import Loop

    T, t_start = 0.01, 100.0
    starts: list[float] = []

    def arrival(wall_s: float) -> float:  # the firmware's samples: 4 ms into each period
        return t_start + math.floor((wall_s - t_start - 0.004) / T) * T + 0.004

    def on_tick(host: FakeHost, wall_s: float) -> None:
        starts.append(wall_s)
        host.fw.odom = SimpleNamespace(wall_s=arrival(wall_s))
        host.fw.odom_seq += 1

    host = FakeHost(on_tick, t0_s=t_start, rate_hz=1.0 / T, stamped=7)
    loop = Loop(host)
    loop.run(False, max_ticks=200)
    dl, lock, wake = loop.deadlines, loop.phase_lock, loop.wake
    assert dl is not None and lock is not None and wake is not None
    t0 = dl.t0_s
    # the lock moved the grid to 1 ms (its lead) after the samples: 5 ms into each period
    assert math.remainder(t0 - (t_start + 0.005), T) == pytest.approx(0.0, abs=1e-9)
    host.wall.t += 0.5  # the caller did something else for half a second
    loop.run(False, max_ticks=300)
    assert loop.deadlines is dl and loop.phase_lock is lock and loop.wake is wake
    assert dl.t0_s == t0 and dl.overruns == 0
    first = starts[200]
    assert starts[199] + 0.5 < first <= starts[199] + 0.5 + T  # no catch-up burst
    assert math.remainder(first - t0, T) == pytest.approx(0.0, abs=1e-9)  # on the locked grid
