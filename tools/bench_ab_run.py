"""One run of tools/bench_ab.py, inside the checkout being measured (run by path, with that
checkout first on PYTHONPATH): its own loop rig at RATE Hz for SECONDS, then one JSON line.

Only what every checkout since a9463f3 (2026-12-15) has is used: tools.bench_loop_runs._rig,
tools.bench_common.processes, Service.run(None, max_ticks=...), Service.counters.ticks.

    python tools/bench_ab_run.py RATE_HZ SECONDS
"""

from __future__ import annotations

import glob
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def process_cpu_ns(pid: int) -> int:
    """Time on a CPU of all a process's threads so far, ns (/proc/PID/task/*/schedstat: exact,
    where /proc/PID/stat counts 10 ms clock ticks). Here, not in tools.bench_common: this file
    runs inside the checkout being measured, whose tools may predate it."""
    total = 0
    for path in glob.glob(f"/proc/{pid}/task/*/schedstat"):
        try:
            with open(path) as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            pass  # a thread that ended meanwhile
    return total


def main(argv: list[str]) -> int:
    rate_hz, seconds = float(argv[0]), float(argv[1])
    import vfo_rt
    from tools.bench_common import processes
    from tools.bench_loop_runs import _rig
    from vfo_rt.core import vfo

    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, rate_hz, Path(tmp))
        try:
            c0, t0, k0 = process_cpu_ns(os.getpid()), time.monotonic(), svc.counters.ticks
            svc.run(None, max_ticks=k0 + max(1, round(seconds * rate_hz)))
            c1, t1 = process_cpu_ns(os.getpid()), time.monotonic()
            ticks = svc.counters.ticks - k0
        finally:
            svc.close()
            sink.close()
    print(json.dumps({
        "code": str(Path(vfo_rt.__file__).resolve().parent.parent),
        "controller": getattr(vfo, "IMPLEMENTATION", "?"),
        "ticks": ticks,
        "wall_s": t1 - t0,
        "cpu_share": (c1 - c0) / 1e9 / (t1 - t0),
        "cpu_per_tick_s": (c1 - c0) / 1e9 / max(ticks, 1),
    }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
