"""The wall-clock loop's phase lock, as arithmetic (no clock, no sockets)."""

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
