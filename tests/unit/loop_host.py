"""A Host for vfo_rt.service.loop.Loop with no links, for the loop's unit tests: a SimClock,
the counters, a firmware stub; what a test wants to see happens in its on_tick / on_step."""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

from vfo_rt.io.clock import SimClock


class FakeHost:
    def __init__(self, on_tick: Callable[[FakeHost, float], None] | None = None,
                 on_step: Callable[[FakeHost, bool], None] | None = None,
                 t0_s: float = 0.0, rate_hz: float = 100.0, stamped: int | None = None) -> None:
        self.wall = SimClock(t0_s)
        self.rate_hz = rate_hz
        self.counters = SimpleNamespace(ticks=0, exceptions=0)
        self.fw: Any = SimpleNamespace(odom_seq=0, odom=None)
        self._on_tick, self._on_step, self._stamped = on_tick, on_step, stamped

    def fds(self) -> list[int]:
        return []

    def stamped_fd(self) -> int | None:
        return self._stamped  # a link stamped by the kernel on arrival: the tick reads it

    def read_links(self, wall_s: float, ready: Any = None) -> bool:
        return False

    def step(self, loop_s: float, wall_s: float, loop_jobs: bool = True, read: bool = False,
             waited: bool = False) -> None:
        if self._on_step is not None:
            self._on_step(self, read)
        self.counters.ticks += 1

    def tick(self, loop_s: float, wall_s: float, waited: bool = False) -> None:
        if self._on_tick is not None:
            self._on_tick(self, wall_s)
        self.step(loop_s, wall_s, read=True)
