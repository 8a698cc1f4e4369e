"""The job table's scheduler alone: which job runs at which tick, on which clock."""

from __future__ import annotations

import time

from vfo_rt.service.scheduler import LOOP, WALL, Scheduler, Task, schedule


class Log:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float, float]] = []

    def job(self, name: str, busy_s: float = 0.0):
        def fn(loop_s: float, wall_s: float) -> None:
            self.calls.append((name, loop_s, wall_s))
            if busy_s:
                t_end = time.perf_counter() + busy_s
                while time.perf_counter() < t_end:
                    pass
        return fn

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


def test_every_tick_jobs_run_every_tick_and_periodic_ones_at_their_rate() -> None:
    log = Log()
    sched = Scheduler.of((Task("each", log.job("each"), 0, 1000, LOOP),
                          Task("eight", log.job("eight"), 8, 1000, WALL)))
    for k in range(128):  # 1 s of 1/128 s ticks (exact in binary), both clocks together
        t = k / 128
        sched.run(t, t)
    assert log.names().count("each") == 128
    runs = [c[2] for c in log.calls if c[0] == "eight"]
    assert runs == [k / 8 for k in range(8)]  # due at once, then on the 1/8 s grid


def test_each_job_reads_its_own_clock() -> None:
    log = Log()
    sched = Scheduler.of((Task("loop", log.job("loop"), 1, 1000, LOOP),
                          Task("wall", log.job("wall"), 1, 1000, WALL)))
    sched.run(0.0, 100.0)
    sched.run(0.5, 101.5)  # the wall clock moved past a period, the loop clock did not
    assert log.names() == ["loop", "wall", "wall"]
    sched.run(1.0, 101.6)
    assert log.names() == ["loop", "wall", "wall", "loop"]


def test_loop_jobs_false_runs_only_the_wall_clock_jobs() -> None:
    log = Log()
    sched = Scheduler.of((Task("control", log.job("control"), 0, 1000, LOOP),
                          Task("fence", log.job("fence"), 10, 1000, LOOP),
                          Task("beat", log.job("beat"), 10, 1000, WALL)))
    sched.run(0.0, 0.0, loop_jobs=False)
    assert log.names() == ["beat"]
    sched.run(0.0, 0.01, loop_jobs=True)
    assert log.names() == ["beat", "control", "fence"]


def test_a_stall_does_not_queue_catch_up_runs() -> None:
    log = Log()
    sched = Scheduler.of((Task("ten", log.job("ten"), 10, 1000, WALL),))
    sched.run(0.0, 0.0)
    sched.run(0.0, 0.75)  # 7 periods late: one run, then the grid starts again from here
    sched.run(0.0, 0.76)
    sched.run(0.0, 0.8)
    sched.run(0.0, 0.85)
    assert [c[2] for c in log.calls] == [0.0, 0.75, 0.85]


def test_a_clock_that_goes_back_starts_the_job_over() -> None:
    """A rebooted firmware's clock starts from zero again: the job is due at once instead of
    waiting until the old time comes back round."""
    log = Log()
    sched = Scheduler.of((Task("fence", log.job("fence"), 8, 1000, LOOP),))
    for t in (50.0, 50.0625, 50.125):
        sched.run(t, t)
    sched.run(0.25, 50.25)  # went back by more than a period
    sched.run(0.3125, 50.3)
    sched.run(0.375, 50.4)
    assert [c[1] for c in log.calls] == [50.0, 50.125, 0.25, 0.375]


def test_runs_and_overruns_are_counted_per_job() -> None:
    log = Log()
    sched = Scheduler.of((Task("slow", log.job("slow", busy_s=0.002), 0, 500, LOOP),
                          Task("quick", log.job("quick"), 0, 100_000, LOOP)))
    for k in range(3):
        sched.run(k * 0.01, k * 0.01)
    rows = {r["job"]: r for r in sched.summary()}
    assert rows["slow"]["runs"] == 3 and rows["slow"]["overruns"] == 3
    assert rows["slow"]["max_us"] >= 2000
    assert rows["quick"]["runs"] == 3 and rows["quick"]["overruns"] == 0


def test_the_service_table_schedules_each_job_once() -> None:
    class Jobs:
        def __getattr__(self, name: str):
            if not name.startswith("job_"):
                raise AttributeError(name)
            return lambda loop_s, wall_s: None

    table = schedule(Jobs())  # type: ignore[arg-type]
    names = [t.name for t in table]
    assert len(names) == len(set(names))
    assert table[0].name == "control" and table[0].rate_hz == 0 and table[0].clock == LOOP
    assert Scheduler.of(table).entries[0].period_s == 0.0
