"""Clocks, the deadline grid and loop statistics, as pure arithmetic (the WallClock against
real time: tests/e2e/test_clock_wall.py)."""

from __future__ import annotations

import random

import pytest

from vfo_rt.io.clock import Deadlines, LoopStats, SimClock


def test_sim_clock_moves_only_when_told() -> None:
    c = SimClock(5.0)
    assert c.now() == 5.0
    c.sleep_until(7.5)
    assert c.now() == 7.5
    c.sleep_until(6.0)  # a deadline in the past returns at once; time never goes back
    assert c.now() == 7.5
    c.advance(0.5)
    assert c.now() == 8.0
    assert c.wait_readable([3, 4], 9.0) == [] and c.now() == 9.0
    c.set(1.0)
    assert c.now() == 1.0


def test_deadlines_do_not_drift_over_1e5_periods() -> None:
    T, t0 = 0.002, 1000.0  # 500 Hz with a large origin, where summed periods would drift
    clock, dl = SimClock(t0), Deadlines(T, t0)
    rng = random.Random(1)
    for k in range(100_000):
        assert dl.k == k
        clock.sleep_until(dl.next())
        clock.advance(rng.uniform(0.0, 0.9 * T))  # tick work always fits in the period
        dl.after_tick(clock.now())
    assert dl.overruns == 0 and dl.skipped == 0 and dl.k == 100_000
    assert dl.next() == t0 + 100_000 * T
    assert abs(dl.next() - (t0 + 200.0)) < 1e-9


def test_overrun_skips_ahead_without_catch_up_burst() -> None:
    T = 0.25  # exact in binary, so grid points compare exactly
    dl = Deadlines(T, 10.0)
    assert dl.next() == 10.0
    assert dl.after_tick(10.1) == 0 and dl.next() == 10.25
    # The tick at 10.25 stalls until 11.1: deadlines 10.5, 10.75 and 11.0 are gone.
    assert dl.after_tick(11.1) == 3
    assert dl.next() == 11.25 and dl.overruns == 1 and dl.skipped == 3 and dl.k == 5
    assert dl.after_tick(11.3) == 0 and dl.next() == 11.5  # back to normal, one tick per slot
    # Ending exactly on the next deadline is not an overrun: that tick just starts at once.
    assert dl.after_tick(11.75) == 0 and dl.next() == 11.75 and dl.overruns == 1
    # Ending exactly on a later grid point: that point is "now", not the future; skip past it.
    assert dl.after_tick(12.5) == 3 and dl.next() == 12.75 and dl.overruns == 2


def test_random_stalls_keep_grid_and_never_burst() -> None:
    T, t0 = 0.01, 3.0
    clock, dl = SimClock(t0), Deadlines(T, t0)
    rng = random.Random(7)
    ran = 0
    for _ in range(5_000):
        clock.sleep_until(dl.next())
        ran += 1
        clock.advance(rng.choice([0.001, 0.004, 0.013, 0.05]))  # some ticks overrun
        now = clock.now()
        dl.after_tick(now)
        assert dl.next() >= now  # never a deadline already in the past: no burst
        assert abs((dl.next() - t0) / T - dl.k) < 1e-6  # on the t0 + k*T grid
    assert dl.overruns > 0 and ran + dl.skipped == dl.k


def test_deadlines_reject_bad_period() -> None:
    with pytest.raises(ValueError):
        Deadlines(0.0, 0.0)


def test_loop_stats_percentiles_on_known_data() -> None:
    st = LoopStats(0.01, capacity=1000)
    for i in range(1, 1001):
        st.record((-1) ** i * i * 1e-3, i * 1e-5)  # |err| = 1..1000 ms, sign alternating
    s = st.summary()
    assert s["window"] == 1000 and s["ticks"] == 1000
    assert s["err_p50_s"] == pytest.approx(0.500)  # nearest rank: a real sample
    assert s["err_p99_s"] == pytest.approx(0.990)
    assert s["err_p999_s"] == pytest.approx(1.000)
    assert s["err_max_s"] == pytest.approx(1.000)
    assert s["err_mean_s"] == pytest.approx(0.0005)
    assert s["tick_p50_s"] == pytest.approx(0.005) and s["tick_max_s"] == pytest.approx(0.01)
    assert s["rate_hz"] == pytest.approx(100.0)


def test_loop_stats_counts_late_ticks_in_its_window() -> None:
    st = LoopStats(0.01, capacity=4)
    for err in (0.0002, 0.0006, 0.0012, -0.002, 0.0007):  # the first falls out of the ring
        st.record(err, 0.0)
    assert st.late_counts(0.0005, 0.001) == [3, 1]  # early ticks are not late
    st.reset()
    assert st.late_counts(0.0005) == [0]


def test_loop_stats_ring_keeps_only_the_last_ticks() -> None:
    st = LoopStats(0.002, capacity=100)
    size = len(st._err)
    for i in range(1, 251):
        st.record(i * 1e-3, 0.0)
    s = st.summary()
    assert s["ticks"] == 250 and s["window"] == 100
    assert s["err_p50_s"] == pytest.approx(0.200)  # window holds 151..250
    assert s["err_max_s"] == pytest.approx(0.250)
    assert len(st._err) == size  # preallocated, no growth


def test_loop_stats_line_and_deadlines() -> None:
    dl = Deadlines(0.01, 0.0)
    st = LoopStats(0.01, deadlines=dl)
    assert "overruns 0" in st.line()  # empty stats still print
    dl.after_tick(0.045)  # missed 0.01 .. 0.04
    for _ in range(10):
        st.record(2e-5, 1.5e-4)
    line = st.line()
    assert line.startswith("loop 100 Hz: err p50 0.02 ms")
    assert "tick p50 0.15 ms" in line and "overruns 1" in line
    assert st.summary()["skipped"] == dl.skipped == 4


def test_overruns_are_logged_with_when_and_how_late() -> None:
    dl = Deadlines(0.01, 0.0)
    dl.after_tick(0.005)  # on time
    dl.after_tick(0.0431)  # should have ended by 0.02
    assert dl.overruns == 1
    (when, late), = dl.recent_overruns
    assert when == 0.0431 and late == pytest.approx(0.0231)
    for _ in range(100):  # bounded: only the newest are kept
        dl.after_tick(dl.next() + 0.015)
    assert len(dl.recent_overruns) == 64 and dl.overruns == 101


def test_deadlines_resume_on_the_same_grid_without_counting_the_pause() -> None:
    dl = Deadlines(0.01, 5.0)
    dl.k = 3
    dl.resume(5.1234)  # a pause the caller chose: not an overrun
    assert dl.next() == pytest.approx(5.13) and dl.next() > 5.1234
    assert dl.overruns == 0 and dl.skipped == 0
    dl.resume(5.0)  # never backwards
    assert dl.next() == pytest.approx(5.13)
    dl.resume(dl.next())  # exactly on a grid point: the next one
    assert dl.next() == pytest.approx(5.14)


def test_loop_stats_reset_starts_the_deadlines_counts_again() -> None:
    dl = Deadlines(0.01, 0.0)
    stats = LoopStats(0.01, deadlines=dl)
    dl.after_tick(0.05)  # far past its deadline
    stats.record(0.04, 0.001)
    assert stats.summary()["overruns"] == 1 and dl.recent_overruns
    stats.reset()
    s = stats.summary()
    assert s["overruns"] == 0 and s["skipped"] == 0 and s["ticks"] == 0
    assert not dl.recent_overruns
