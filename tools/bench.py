"""vfo-rt benchmarks: one command, one table.

    python -m tools.bench [--quick] [--only NAME,...] [--json]

Each figure is printed next to a baseline measured in the same run, their ratio, the target and
PASS/MISS; the figures that miss are listed at the end. Benchmarks (for --only):

  controller  VfoController.step on SimA poses vs. a plain pure-pursuit step
  planner     plan() at 1e3..1e6 way-points: time and tracemalloc peak per way-point
  simulate    simulate() SimA at 100 Hz, simulated seconds per wall second
  loop        the Service's wall-clock loop against vfo-sim in real time, at 50/100/200/500 Hz,
              vs. a naive time.sleep(T) loop doing the same work
  odom_age    odometry age at use at 50 Hz (sample arrival -> setpoint computed from it)
  lockstep    SimA through the real vfo-sim and vfo-rt processes over MAVLink in lockstep
  mission     mission upload over UDP into vfo-rt vs. a bare pymavlink responder
  memory      resident size of the vfo-rt process, idle and with a 10^4-item mission
  ab          the 100 Hz loop's CPU share against the code issue 17 measured (a9463f3), in
              alternating runs of each checkout (tools.bench_ab; needs git and pip)

--quick shortens the real-time runs (3 s per loop rate) and the repetitions; the figures are then
rougher but every row is still produced. Run from the repository root.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import platform
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from tools.bench_common import BenchConfig, Result, Row

Bench = Callable[[BenchConfig], Result]


# name -> (module in tools, function); imported only when selected.
BENCHES: dict[str, tuple[str, str]] = {
    "controller": ("bench_control", "bench_controller"),
    "planner": ("bench_control", "bench_planner"),
    "simulate": ("bench_control", "bench_simulate"),
    "loop": ("bench_loop", "bench_loop"),
    "odom_age": ("bench_loop", "bench_odom_age"),
    "lockstep": ("bench_lockstep", "bench_lockstep"),
    "mission": ("bench_mission", "bench_mission"),
    "memory": ("bench_mission", "bench_memory"),
    "ab": ("bench_ab", "bench_ab"),
}
NAMES = tuple(BENCHES)


def _load(name: str) -> Bench:
    module, fn = BENCHES[name]
    return getattr(importlib.import_module(f"tools.{module}"), fn)


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    a = abs(v)
    if a == 0 or 0.01 <= a < 1e6:
        return f"{v:.4g}" if a < 1000 else f"{v:.0f}"
    return f"{v:.3g}"


def table(rows: list[Row]) -> str:
    head = ("figure", "value", "baseline", "ratio", "target", "result")
    body = []
    for r in rows:
        base = "-" if r.baseline is None else f"{_fmt(r.baseline * r.scale)} ({r.baseline_name})"
        ratio = "-" if r.ratio is None else f"{r.ratio:.3g}"
        body.append((r.figure, f"{_fmt(r.value * r.scale)} {r.unit}", base, ratio,
                     r.target.text if r.target else "-", r.verdict))
    widths = [max(len(x[i]) for x in (head, *body)) for i in range(len(head))]

    def line(cells: tuple[str, ...]) -> str:
        return " | ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()

    sep = "-+-".join("-" * w for w in widths)
    return "\n".join([line(head), sep, *(line(b) for b in body)])


def machine() -> dict[str, str]:
    model = "?"
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                model = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return {"nproc": str(os.cpu_count()), "cpu": model, "python": platform.python_version(),
            "platform": platform.platform()}


def loadavg() -> str:
    """1-minute load average (other work on the machine shifts the real-time figures)."""
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs (3 s per loop rate)")
    ap.add_argument("--only", default=None, metavar="NAME,...",
                    help=f"run only these ({', '.join(NAMES)})")
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # smoke test sizes
    a = ap.parse_args(argv)
    names = list(NAMES)
    if a.only:
        names = [n.strip() for n in a.only.split(",") if n.strip()]
        bad = [n for n in names if n not in NAMES]
        if bad:
            ap.error(f"unknown benchmark(s) {', '.join(bad)}; choose from {', '.join(NAMES)}")
    cfg = BenchConfig(quick=a.quick or a.tiny, tiny=a.tiny)
    rows: list[Row] = []
    notes: list[str] = []
    failed: list[str] = []
    t_all = time.monotonic()
    load0 = loadavg()
    for name in names:
        t0 = time.monotonic()
        if not a.json:
            print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        try:
            res = _load(name)(cfg)
        except Exception as exc:  # one broken benchmark must not hide the others' figures
            traceback.print_exc()
            failed.append(f"{name}: {type(exc).__name__}: {exc}")
            continue
        rows += res.rows
        notes += res.notes
        if not a.json:
            print(f"[bench] {name} done in {time.monotonic() - t0:.1f} s", file=sys.stderr,
                  flush=True)
    misses = [r for r in rows if r.verdict == "MISS"]
    load = f"{load0} at start, {loadavg()} at end"
    if a.json:
        out = {
            "machine": machine(),
            "quick": cfg.quick,
            "loadavg_1min": load,
            "rows": [{"figure": r.figure, "value": r.value * r.scale, "unit": r.unit,
                      "baseline": None if r.baseline is None else r.baseline * r.scale,
                      "baseline_name": r.baseline_name, "ratio": r.ratio,
                      "target": r.target.text if r.target else None, "result": r.verdict}
                     for r in rows],
            "notes": notes,
            "misses": [r.figure for r in misses],
            "errors": failed,
        }
        print(json.dumps(out, indent=2))
    else:
        m = machine()
        print(f"vfo-rt benchmarks{' (--quick)' if cfg.quick else ''}: {m['nproc']} CPUs, "
              f"{m['cpu']}, Python {m['python']}, {time.monotonic() - t_all:.0f} s, "
              f"load average {load}")
        print()
        print(table(rows))
        if notes:
            print()
            for n in notes:
                print(f"  {n}")
        print()
        if misses:
            print(f"MISS ({len(misses)}): " + "; ".join(r.figure for r in misses))
        else:
            print("all figures with a target PASS")
        for f in failed:
            print(f"ERROR {f}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
