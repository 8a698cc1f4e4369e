"""Throughput of `vfo-rt evaluate`: mission runs per second with 1 and 2 worker processes, and
the wall time of 10^4 runs through the command line (a benchmark, not a test; <= 2 minutes).

    python -m tools.bench_evaluate [--small 480] [--big 10000] [--tiny]

The runs: the seeded mission set (simA, simB, 20 random missions, a square, a zig-zag) x
VFO_ETA values, at the service's defaults. --jobs 2 must return the rows of --jobs 1 (checked
here too); the goal is >= 1.8x on 2 cores and 10^4 runs in under a minute. On a shared
machine the absolute figures are noisy: read the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vfo_rt.cli.eval_jobs import Run, default_workers, execute, plant_defaults
from vfo_rt.core import sim, vfo
from vfo_rt.mavlink.params import PARAM_DEFS
from vfo_rt.testing.mission_set import mission_set

ROOT = Path(__file__).resolve().parents[1]
N_RANDOM = 20
ETA_LO, ETA_HI = 0.5, 4.5


def _runs(n_runs: int) -> tuple[list[Run], dict]:  # type: ignore[type-arg]
    missions = mission_set(N_RANDOM)
    n_eta = max(1, -(-n_runs // len(missions)))
    etas = [ETA_LO + (ETA_HI - ETA_LO) * i / max(n_eta - 1, 1) for i in range(n_eta)]
    keys = [(m, e) for m in missions for e in etas][:n_runs]
    return [Run(i, m, (("VFO_ETA", e),), 0) for i, (m, e) in enumerate(keys)], missions


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the pool's workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _rate(runs: list[Run], missions: dict, workers: int) -> tuple[float, float, list]:  # type: ignore[type-arg]
    """(runs per wall second, CPU ms per run, rows)."""
    defaults = {d.name: d.default for d in PARAM_DEFS}
    t0, c0 = time.perf_counter(), _cpu_s()
    rows = execute(runs, missions, defaults, plant_defaults(), 600.0, workers=workers)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    return len(runs) / wall, 1e3 * cpu / len(runs), rows


def _cli_wall(n_runs: int) -> tuple[float, int]:
    n_missions = N_RANDOM + 4
    n_eta = max(1, -(-n_runs // n_missions))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "runs.csv"
        cmd = [sys.executable, "-m", "vfo_rt.cli", "evaluate", "--mission-set", str(N_RANDOM),
               "--grid", f"VFO_ETA={ETA_LO}:{ETA_HI}:{n_eta}", "--no-progress", "--csv",
               str(out)]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        t0 = time.perf_counter()
        p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                           env=env, cwd=ROOT)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise SystemExit(f"vfo-rt evaluate failed ({p.returncode}):\n{p.stderr}")
        n = len(out.read_text().splitlines()) - 1
    return wall, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--small", type=int, default=480, help="runs of the 1- and 2-worker rates")
    ap.add_argument("--big", type=int, default=10_000, help="runs of the command-line figure")
    ap.add_argument("--tiny", action="store_true", help="a few runs: checks the code paths")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    small, big = (8, 24) if a.tiny else (a.small, a.big)
    runs, missions = _runs(small)
    r1, cpu1, rows1 = _rate(runs, missions, 1)
    r2, cpu2, rows2 = _rate(runs, missions, 2)
    same = json.dumps(rows1) == json.dumps(rows2)
    wall, n_big = _cli_wall(big)
    fig = {"controller": vfo.IMPLEMENTATION, "simulator": sim.IMPLEMENTATION,
           "cores": default_workers(), "runs_small": len(runs), "jobs1_runs_per_s": r1,
           "jobs2_runs_per_s": r2, "speedup_2_over_1": r2 / r1, "jobs1_cpu_ms_per_run": cpu1,
           "jobs2_cpu_ms_per_run": cpu2, "load_avg_1min": os.getloadavg()[0], "rows_equal": same,
           "cli_runs": n_big, "cli_wall_s": wall, "cli_runs_per_s": n_big / wall}
    if a.json:
        print(json.dumps(fig, indent=2))
    else:
        print(f"controller {fig['controller']}, simulator {fig['simulator']}, "
              f"{fig['cores']} cores usable")
        print(f"--jobs 1: {r1:8.1f} runs/s, {cpu1:.2f} CPU ms/run ({len(runs)} runs)")
        print(f"--jobs 2: {r2:8.1f} runs/s, {cpu2:.2f} CPU ms/run; speed-up {r2 / r1:.2f}x "
              f"(goal >= 1.8x on 2 cores); rows equal: {'yes' if same else 'NO'}")
        print(f"vfo-rt evaluate, {n_big} runs, all cores: {wall:.1f} s wall "
              f"({n_big / wall:.0f} runs/s; goal 10^4 runs < 60 s)")
        print(f"load average {fig['load_avg_1min']:.1f} (a busy machine: read the CPU ms/run; "
              "their ratio is the pool's overhead)")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
