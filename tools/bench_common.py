"""Shared pieces of the benchmarks: result rows, repetition, processes, the SimA mission.

A benchmark is a function `run(cfg) -> Result`; `tools.bench` runs the selected ones and prints
one table. Rows carry the measured value, the baseline measured in the same run, and the target
as a predicate, so the table can say PASS/MISS without knowing what a figure means.
"""

from __future__ import annotations

import gc
import math
import statistics
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from vfo_rt import testing
from vfo_rt.testing import Harness

ROOT = Path(__file__).resolve().parents[1]

# SimA of the paper, as the built-in mission file has it (start pose = its home row).
SIMA_START = (0.0, -4.0, 3.5)


@dataclass(frozen=True)
class Target:
    """`text` as printed; `ok(value, baseline)` decides PASS/MISS."""

    text: str
    ok: Callable[[float, float | None], bool]


def at_most(limit: float, text: str) -> Target:
    return Target(text, lambda v, b: v <= limit)


def at_least(limit: float, text: str) -> Target:
    return Target(text, lambda v, b: v >= limit)


@dataclass
class Row:
    figure: str
    value: float
    unit: str
    baseline: float | None = None
    baseline_name: str = ""
    target: Target | None = None
    scale: float = 1.0  # printed value = value * scale (e.g. s -> ms)

    @property
    def ratio(self) -> float | None:
        if self.baseline is None or self.baseline == 0:
            return None
        return self.value / self.baseline

    @property
    def verdict(self) -> str:
        if self.target is None:
            return "-"
        return "PASS" if self.target.ok(self.value, self.baseline) else "MISS"


@dataclass
class Result:
    rows: list[Row] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class BenchConfig:
    quick: bool = False
    tiny: bool = False  # smoke-test sizes: checks the code path runs, measures nothing useful


def median(values: list[float]) -> float:
    return statistics.median(values)


def repeat_interleaved(fns: dict[str, Callable[[], float]], repeats: int) -> dict[str, float]:
    """Call each fn `repeats` times, interleaved (A B A B ...) so slow phases of a shared machine
    hit all of them alike; returns the median of what each returned."""
    got: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            gc.collect()
            got[k].append(fn())
    return {k: median(v) for k, v in got.items()}


# --- processes -------------------------------------------------------------------------------


@contextmanager
def processes() -> Iterator[Harness]:
    """The child processes of one benchmark (run from the checkout, so `-m tools.x` works);
    all stopped on the way out."""
    with Harness(cwd=ROOT) as h:
        yield h


def start_sim(procs: Harness, *extra: str, prefix: list[str] | None = None,
              start: tuple[float, float, float] = SIMA_START) -> tuple[subprocess.Popen, int]:
    """vfo-sim on a free TCP port at `start` (theta, x, y); returns (process, port) once it
    listens. `prefix` goes before "-m firmware_sim" (e.g. a profiler)."""
    return testing.start_sim(procs, *extra, start=start, prefix=prefix or ())


def vm_rss_kib(pid: int) -> int:
    """Resident set size of a process, from /proc/PID/status (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


# --- the paper's mission ---------------------------------------------------------------------
def sima_items() -> list:
    from vfo_rt.mission.files import builtin_mission, read_mission_file

    return read_mission_file(builtin_mission("simA"))


def lap_items(laps: int = 3) -> list:
    """A mission that keeps a rover busy for minutes (for the real-time loop runs): home at the
    origin, then `laps` times round a 4 m x 2 m rectangle (12 m a lap, 30 s at 0.4 m/s)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from vfo_rt.mission.items import MissionItem

    local, wp = mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT
    corners = [(4.0, 0.0), (4.0, 2.0), (0.0, 2.0), (0.0, 0.0)] * laps
    return [MissionItem(0, local, wp), *(
        MissionItem(i, local, wp, param2=0.05, param4=math.nan, x=x, y=y)
        for i, (x, y) in enumerate(corners, start=1))]


def sima_plan():
    """The SimA plan with the paper's gains (kp 5, eta 3.5, U2 0.4, eps 5 mm from the file)."""
    from vfo_rt.mission.route import RouteSettings, build_route

    start = (SIMA_START[1], SIMA_START[2])
    route = build_route(sima_items(), RouteSettings(kp=5.0, eta=3.5, u2_mps=0.4), start_xy=start)
    assert route.plan is not None
    return route.plan
