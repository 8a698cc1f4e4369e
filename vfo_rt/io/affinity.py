"""CPU affinity for `vfo-rt run --cpus` and `vfo-sim --cpus` (Linux's sched_setaffinity).

Two uses:
- on a robot, keep the control loop on a CPU of its own, away from cameras and logging;
- in lockstep, put the simulator and the service on the same CPU. They take turns strictly (one
  waits in select() while the other works), so sharing a CPU costs nothing, and each hand-over
  becomes a switch on that CPU instead of a wake-up sent to the other one, which on a virtual
  machine is slow. BENCHMARKS.md has the figures.
"""

from __future__ import annotations

import os


def parse_cpu_list(text: str) -> frozenset[int]:
    """'2', '0,2' or '0-3' (the kernel's cpulist form, as taskset -c takes) -> CPU numbers.
    Raises ValueError with the reason."""
    cpus: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"--cpus {text!r}: expected CPU numbers like 1, 0,2 or 0-3") from None
        if a < 0 or b < a:
            raise ValueError(f"--cpus {text!r}: {part!r} is not a CPU range")
        cpus.update(range(a, b + 1))
    return frozenset(cpus)


def allowed_cpus() -> frozenset[int] | None:
    """The CPUs this process may run on, or None where the OS has no affinity call."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    return frozenset(os.sched_getaffinity(0))


def pin_process(cpus: frozenset[int]) -> None:
    """Run this process (all its threads, and those it starts later) on `cpus` only. Raises
    ValueError with the CPUs that exist when the set names another one or the OS refuses it
    (a cpuset without them, no affinity call)."""
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError("--cpus: this operating system has no CPU affinity call")
    n = os.cpu_count() or 1
    if not cpus or max(cpus) >= n:
        raise ValueError(f"--cpus {format_cpus(cpus)}: this computer has CPUs "
                         f"{format_cpus(set(range(n)))}")
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:  # EINVAL: none of them in this process's cpuset
        raise ValueError(f"--cpus {format_cpus(cpus)}: refused ({exc.strerror}); this process "
                         f"runs on CPUs {format_cpus(allowed_cpus() or set())}") from None
    # Threads started at import (numpy's BLAS pool) keep their own mask: set each one's too.
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:  # ended meanwhile
            pass


def format_cpus(cpus: frozenset[int] | set[int]) -> str:
    """The cpulist form back: {0, 1, 2, 5} -> '0-2,5'."""
    runs: list[list[int]] = []
    for c in sorted(cpus):
        if runs and c == runs[-1][-1] + 1:
            runs[-1].append(c)
        else:
            runs.append([c])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs) or "none"


def lockstep_cpu() -> int | None:
    """The CPU a launcher puts a lockstep simulator and service on: the highest one it may use
    (the launcher itself tends to run on the lowest), or None with one CPU or no affinity call,
    where pinning would change nothing."""
    allowed = allowed_cpus()
    if not allowed or len(allowed) < 2:
        return None
    return max(allowed)
