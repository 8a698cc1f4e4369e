"""How late the control ticks start while a mission is predicted beside the loop (an upload
or a re-plan under way: service/planning.py's worker thread). Prints the figures; not a test.

    python3 -m tools.plan_beside_loop [--seconds 20] [--rate 50]

The service flies laps against a real-time vfo-sim (the loop benchmark's rig) while a thread
predicts a 500-way-point mission again and again, half a second apart (about half the time
busy). Once with the loop's GIL switch interval (`vfo_rt.service.loop.GIL_SWITCH_S`), once
with CPython's default of 5 ms: tick start error percentiles, ticks started late by more
than 1 and 5 ms, overruns.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

from tools.bench_common import processes
from tools.bench_loop_runs import _rig
from tools.bench_mission import mission_items
from vfo_rt.mavlink.mission_plan import predict_prepared, prepare_mission
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.service import loop as loop_mod

CPYTHON_SWITCH_S = 0.005


def run(switch_s: float, seconds: float, rate_hz: float) -> str:
    prep = prepare_mission(mission_items(500), ParamStore().snapshot(), None, None,
                           predict=False)
    kept = loop_mod.GIL_SWITCH_S
    loop_mod.GIL_SWITCH_S = switch_s
    took: list[float] = []
    stop = threading.Event()

    def planner() -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            predict_prepared(prep)
            took.append(time.perf_counter() - t0)
            stop.wait(0.5)

    try:
        with processes() as procs, tempfile.TemporaryDirectory() as tmp:
            svc, sink = _rig(procs, rate_hz, Path(tmp))
            worker = threading.Thread(target=planner, name="predict")
            try:
                svc.stats.reset()
                worker.start()
                svc.run(None, max_ticks=svc.counters.ticks + round(seconds * rate_hz))
            finally:
                stop.set()
                if worker.is_alive():
                    worker.join()
                svc.close()
                sink.close()
            s = svc.stats.summary()
            late1, late5 = svc.stats.late_counts(0.001, 0.005)
    finally:
        loop_mod.GIL_SWITCH_S = kept
    each = sum(took) / len(took) if took else float("nan")
    return (f"GIL switch {switch_s * 1e3:g} ms: {len(took)} predictions of {each:.3f} s;"
            f" tick start error p99 {s['err_p99_s'] * 1e3:.2f} ms, p99.9"
            f" {s['err_p999_s'] * 1e3:.2f} ms, max {s['err_max_s'] * 1e3:.2f} ms; late > 1 ms"
            f" {late1}, > 5 ms {late5} of {s['window']} ticks; overruns {s['overruns']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz")
    args = ap.parse_args()
    print(f"{args.rate:g} Hz loop, {args.seconds:g} s each, a 500-way-point prediction beside it:")
    for switch_s in (loop_mod.GIL_SWITCH_S, CPYTHON_SWITCH_S):
        print("  " + run(switch_s, args.seconds, args.rate), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
