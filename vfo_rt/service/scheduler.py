"""The loop's periodic jobs in one table, ArduPilot SCHED_TASK style: (job, rate, budget).

The table names each job by reference (`jobs.job_control`), so a search for a job's name
finds the one place that schedules it; `Jobs` says what the table needs of its owner.

`rate_hz = 0` means every control tick. Jobs on the WALL clock keep ground-station timing
(heartbeats, protocol timeouts) real even when the control loop follows the firmware's clock.
A job that takes longer than its budget is counted, never skipped or retried.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

LOOP, WALL = "loop", "wall"


Job = Callable[[float, float], None]  # fn(loop_s, wall_s)


@dataclass(frozen=True, slots=True)
class Task:
    name: str  # for reports
    job: Job
    rate_hz: float  # 0: every tick
    budget_us: int
    clock: str = WALL


class Jobs(Protocol):
    """What the table schedules (the service implements it)."""

    def job_control(self, loop_s: float, wall_s: float) -> None: ...
    def job_telemetry(self, loop_s: float, wall_s: float) -> None: ...
    def job_protocols(self, loop_s: float, wall_s: float) -> None: ...
    def job_failsafes(self, loop_s: float, wall_s: float) -> None: ...
    def job_fence(self, loop_s: float, wall_s: float) -> None: ...
    def job_vehicle_upkeep(self, loop_s: float, wall_s: float) -> None: ...
    def job_loop_report(self, loop_s: float, wall_s: float) -> None: ...


def schedule(j: Jobs) -> tuple[Task, ...]:
    """The one table, bound to its owner's jobs."""
    return (
        Task("control", j.job_control, 0, 1000, LOOP),  # controller step, setpoint out
        Task("telemetry", j.job_telemetry, 50, 1000),  # each GCS stream at its own interval
        Task("protocols", j.job_protocols, 20, 500),  # mission/parameter retries, timeouts
        Task("failsafes", j.job_failsafes, 10, 200),  # odometry timeout, ground station lost
        Task("fence", j.job_fence, 10, 300, LOOP),  # the measured pose against the geofence
        Task("vehicle_upkeep", j.job_vehicle_upkeep, 2, 500),  # companion heartbeat, arm/mode
        Task("loop_report", j.job_loop_report, 0.1, 500),  # loop statistics log line
    )


@dataclass(slots=True)
class _Entry:
    task: Task
    fn: Callable[[float, float], None]
    period_s: float = 0.0  # 0: every tick
    next_s: float = 0.0
    runs: int = 0
    overruns: int = 0
    max_us: float = 0.0
    on_loop: bool = False  # the task's clock is LOOP (read every tick: kept here, not looked up)
    budget_us: int = 0


@dataclass
class Scheduler:
    entries: list[_Entry] = field(default_factory=list)

    @classmethod
    def of(cls, table: tuple[Task, ...]) -> Scheduler:
        return cls([_Entry(t, t.job, 1.0 / t.rate_hz if t.rate_hz > 0.0 else 0.0,
                           on_loop=t.clock == LOOP, budget_us=t.budget_us) for t in table])

    def run(self, loop_s: float, wall_s: float, loop_jobs: bool = True) -> None:
        """Run every job that is due; fn(loop_s, wall_s). loop_jobs=False runs only the
        wall-clock jobs (the firmware's clock has not moved)."""
        # Every tick walks the whole table, most entries not due: what a walk reads is kept
        # on the entry itself (no Task lookups) and in locals.
        perf = time.perf_counter
        for e in self.entries:
            if e.on_loop:
                if not loop_jobs:
                    continue
                now = loop_s
            else:
                now = wall_s
            period = e.period_s
            if period:
                nxt = e.next_s
                if now < nxt:
                    if nxt - now <= period:
                        continue
                    nxt = 0.0  # the clock went back (firmware reboot): start over
                # Stay on the grid, but never queue catch-up runs after a stall.
                nxt = nxt + period if nxt else now + period
                e.next_s = nxt if nxt > now else now + period
            t0 = perf()
            e.fn(loop_s, wall_s)
            us = (perf() - t0) * 1e6
            e.runs += 1
            if us > e.max_us:
                e.max_us = us
            if us > e.budget_us:
                e.overruns += 1

    def summary(self) -> list[dict]:
        return [
            {"job": e.task.name, "rate_hz": e.task.rate_hz, "budget_us": e.task.budget_us,
             "runs": e.runs, "overruns": e.overruns, "max_us": round(e.max_us, 1)}
            for e in self.entries
        ]
