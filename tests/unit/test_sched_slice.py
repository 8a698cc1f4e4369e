"""vfo_rt.io.sched_slice: the loop thread's short slice, set while inside and put back, the
policy and nice value untouched, other policies left alone; the wall-clock loop runs in it."""

from __future__ import annotations

import os
import threading

import pytest

from vfo_rt.io import sched_slice


def _supported() -> bool:
    with sched_slice.short_slice() as got:
        return got


needs_slices = pytest.mark.skipif(
    not _supported(), reason="this kernel keeps no custom slice for normal threads (Linux 6.12+)")


def _in_thread(fn):  # each case in a thread of its own: its policy changes die with it
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(10)
    return out[0]


@needs_slices
def test_the_slice_is_short_inside_and_as_before_after() -> None:
    def case():
        before = sched_slice.get_attr()
        with sched_slice.short_slice() as got:
            inside = sched_slice.slice_ns()
            attr = sched_slice.get_attr()
        return got, before, inside, attr, sched_slice.get_attr()

    got, before, inside, attr, after = _in_thread(case)
    assert got and inside == round(sched_slice.SLICE_S * 1e9)
    assert attr[1] == before[1] and attr[3] == before[3]  # policy, nice: as they were
    assert after == before


@needs_slices
def test_the_nice_value_and_a_batch_policy_are_kept() -> None:
    def case():
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, 0, 5)  # this thread only (Linux: nice is per thread)
        with sched_slice.short_slice(0.0002) as got:
            attr = sched_slice.get_attr()
        return got, attr

    got, attr = _in_thread(case)
    assert got and attr[1] == os.SCHED_BATCH and attr[3] == 5 and attr[5] == 200_000


@pytest.mark.skipif(sched_slice.get_attr() is None, reason="no sched_getattr here")
def test_another_policy_is_left_alone() -> None:
    def case():
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        before = sched_slice.get_attr()
        with sched_slice.short_slice() as got:
            inside = sched_slice.get_attr()
        return got, before, inside

    got, before, inside = _in_thread(case)
    assert not got and inside == before


@needs_slices
@pytest.mark.parametrize("on", [True, False])
def test_the_wall_clock_loop_runs_on_the_short_slice_unless_told_not_to(on: bool) -> None:
    from tests.unit.loop_host import FakeHost
    from vfo_rt.service.loop import Loop

    seen: list[int | None] = []  # the wall-clock loop's ticks
    seen_vehicle_clock: list[int | None] = []  # its steps without a read

    def on_step(host: FakeHost, read: bool) -> None:
        if not read:  # the vehicle clock's loop steps without reading
            seen_vehicle_clock.append(sched_slice.slice_ns())

    def host() -> FakeHost:
        return FakeHost(lambda h, t: seen.append(sched_slice.slice_ns()), on_step)

    def case():
        before = sched_slice.slice_ns()
        Loop(host(), phase_lock=False, short_slice=on).run(False, max_ticks=3)
        Loop(host(), phase_lock=False, short_slice=on).run(True, max_ticks=2)  # vehicle clock
        return before, sched_slice.slice_ns()

    before, after = _in_thread(case)
    short = round(sched_slice.SLICE_S * 1e9)
    assert seen == ([short] * 3 if on else [before] * 3)
    assert seen_vehicle_clock == [before] * 2  # lockstep: both sides take turns, no slice
    assert after == before
