"""The pure maths: controller step, planner, in-process simulation.

The controller's baseline is `tools.pure_pursuit.PurePursuit`, run as Python. The service runs
the controller compiled with mypyc, so a what-if row also times a mypyc-compiled copy of the
baseline (compiled into a temporary folder for the run), and one times the controller's own
source as Python: the laws compared like for like, both ways.
"""

from __future__ import annotations

import importlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from types import ModuleType

from tools.bench_common import (
    SIMA_START,
    BenchConfig,
    Result,
    Row,
    Target,
    at_least,
    at_most,
    repeat_interleaved,
    sima_plan,
)
from tools.pure_pursuit import PurePursuit
from vfo_rt.core.native import load_python_controller
from vfo_rt.core.planner import Waypoint, plan
from vfo_rt.core.simulation import simulate
from vfo_rt.core.unicycle import step_exact, wrap_pi
from vfo_rt.core.vfo import (
    IMPLEMENTATION,
    IMPLEMENTATION_NOTE,
    ControllerConfig,
    Limits,
    VfoController,
)

Pose = tuple[float, float, float, float]  # t, theta (wrapped), x, y


def compiled_pursuit(workdir: Path) -> tuple[ModuleType | None, str]:
    """tools/pure_pursuit.py compiled by mypyc under another module name, or (None, why)."""
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        return None, "no C compiler"
    try:
        import mypyc  # noqa: F401
    except ImportError:
        return None, "mypyc (mypy) not installed"
    src = Path(__file__).with_name("pure_pursuit.py")
    shutil.copy(src, workdir / "pure_pursuit_mypyc.py")
    root = str(Path(__file__).resolve().parents[1])  # so mypy finds vfo_rt
    env = dict(os.environ, MYPYPATH=root)
    r = subprocess.run([sys.executable, "-m", "mypyc", "pure_pursuit_mypyc.py"], cwd=workdir,
                       env=env, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        return None, f"mypyc failed: {(r.stdout + r.stderr).strip().splitlines()[-1:]}"
    sys.path.insert(0, str(workdir))
    try:
        return importlib.import_module("pure_pursuit_mypyc"), "mypyc"
    finally:
        sys.path.remove(str(workdir))


def sima_poses(rate_hz: float = 100.0) -> list[Pose]:
    """The poses a SimA run at rate_hz measures, as the controller sees them (theta wrapped)."""
    r = simulate(sima_plan(), ControllerConfig(), SIMA_START, rate_hz, record=True)
    tr = r.trace
    return [(t, wrap_pi(th), x, y) for t, th, x, y in zip(tr["t"], tr["theta"], tr["x"], tr["y"])]


def _time_steps(make, poses: list[Pose]) -> float:
    """CPU ns per step over all poses, fresh controller (CPU time: a shared machine's other
    load doesn't count against us)."""
    ctl = make()
    step = ctl.step
    t0 = time.process_time_ns()
    for t, th, x, y in poses:
        step(t, th, x, y)
    return (time.process_time_ns() - t0) / len(poses)


def bench_controller(cfg: BenchConfig) -> Result:
    limits = Limits(omega_max_radps=2.0)
    p = sima_plan()
    poses = sima_poses()
    if cfg.tiny:
        poses = poses[:200]
    ccfg = ControllerConfig(limits=limits)
    start = (SIMA_START[1], SIMA_START[2])
    wps = [(w.x_m, w.y_m) for w in p.waypoints]
    eps = p.waypoints[0].eps_m

    py = load_python_controller()
    py_cfg = py.ControllerConfig(limits=py.Limits(omega_max_radps=2.0))

    def vfo() -> float:
        return _time_steps(lambda: VfoController(p, ccfg), poses)

    def vfo_python() -> float:
        return _time_steps(lambda: py.VfoController(p, py_cfg), poses)

    def pursuit() -> float:
        return _time_steps(lambda: PurePursuit(start, wps, 0.3, 0.4, eps, limits), poses)

    jobs = {"vfo": vfo, "py": vfo_python, "pp": pursuit}
    tmp = tempfile.TemporaryDirectory(prefix="vfo-bench-pp-")
    pp_c, pp_c_why = (None, "skipped (tiny)") if cfg.tiny else compiled_pursuit(Path(tmp.name))
    if pp_c is not None:
        jobs["ppc"] = lambda: _time_steps(
            lambda: pp_c.PurePursuit(start, wps, 0.3, 0.4, eps, limits), poses)
    repeats = 3 if cfg.tiny else (9 if cfg.quick else 31)
    got = repeat_interleaved(jobs, repeats)
    tmp.cleanup()
    target = Target("<= 3000 ns and <= baseline", lambda v, b: v <= 3000.0 and b is not None
                    and v <= b)
    res = Result([
        Row(f"controller.step (SimA poses, w_max 2, status), {IMPLEMENTATION}", got["vfo"],
            "ns", got["pp"], "pure pursuit", target),
        Row("what-if: controller.step, the same source run as Python", got["py"], "ns",
            got["pp"], "pure pursuit"),
    ])
    if "ppc" in got:
        res.rows.append(Row(f"what-if: controller.step {IMPLEMENTATION} vs pure pursuit mypyc",
                            got["vfo"], "ns", got["ppc"], "pure pursuit, mypyc"))
    else:
        res.notes.append(f"pure pursuit compiled with mypyc: not measured ({pp_c_why})")
    res.notes.append(f"controller.step: {len(poses)} SimA poses (100 Hz), CPU time per step, "
                     f"median of {repeats} interleaved runs; the service's controller is "
                     f"{IMPLEMENTATION} ({IMPLEMENTATION_NOTE}); the pure-pursuit baseline "
                     "runs as Python")
    return res


# --- planner ---------------------------------------------------------------------------------
def zigzag(n: int) -> list[Waypoint]:
    """n way-points 0.5 m apart in x, y = 2 sin(0.7 i), every fifth one approached backward."""
    return [Waypoint(0.5 * i, 2.0 * math.sin(0.7 * i), -1 if i % 5 == 4 else 1, 0.05, 0.4, i + 1)
            for i in range(1, n + 1)]


def bench_planner(cfg: BenchConfig) -> Result:
    if cfg.tiny:
        sizes = [100, 1000]
    elif cfg.quick:
        sizes = [10**3, 10**4, 10**5]
    else:
        sizes = [10**3, 10**4, 10**5, 10**6]
    res = Result()
    ref_ns = ref_b = None
    total_1e5 = None
    for n in sizes:
        wps = zigzag(n)
        repeats = 3 if n >= 10**6 or cfg.tiny else 7

        def run(wps: list[Waypoint] = wps) -> float:
            t0 = time.perf_counter()
            plan(wps, 0.0, 5.0, 3.5, start_xy=(0.0, 0.0))
            return time.perf_counter() - t0

        t = repeat_interleaved({"plan": run}, repeats)["plan"]
        tracemalloc.start()
        plan(wps, 0.0, 5.0, 3.5, start_xy=(0.0, 0.0))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        per_ns, per_b = t / n * 1e9, peak / n
        if ref_ns is None:
            ref_ns, ref_b = per_ns, per_b
        if n == 10**5:
            total_1e5 = t
        lin = at_most(2.0 * ref_ns, "<= 2x baseline (linear)")
        res.rows.append(Row(f"planner.plan N={n:.0e} time per way-point", per_ns, "ns/wp",
                            ref_ns, f"N={sizes[0]:.0e}", lin))
        res.rows.append(Row(f"planner.plan N={n:.0e} peak memory per way-point", per_b, "B/wp",
                            ref_b, f"N={sizes[0]:.0e}"))
        res.notes.append(f"planner N={n:.0e}: {t * 1e3:.1f} ms, peak {peak / 2**20:.1f} MiB "
                         f"(tracemalloc, way-point list excluded), median of {repeats}")
    if total_1e5 is not None:
        res.rows.append(Row("planner.plan N=1e+05 total", total_1e5, "s",
                            target=at_most(0.2, "<= 0.2 s")))
    return res


# --- in-process simulation -------------------------------------------------------------------
def plant_only_speed(steps: int, rate_hz: float) -> float:
    """Simulated s per wall s of the unicycle alone over the same number of steps."""
    dt = 1.0 / rate_hz
    th, x, y = SIMA_START
    t0 = time.perf_counter()
    for _ in range(steps):
        th, x, y = step_exact(wrap_pi(th), x, y, 0.5, 0.4, dt)
    return steps * dt / (time.perf_counter() - t0)


def sima_sim_speed(rate_hz: float = 100.0) -> tuple[float, float]:
    """(simulated s per wall s, simulated s) of simulate() on SimA."""
    p = sima_plan()
    t0 = time.perf_counter()
    r = simulate(p, ControllerConfig(), SIMA_START, rate_hz)
    wall = time.perf_counter() - t0
    assert r.complete, "SimA did not complete"
    return r.end_time_s / wall, r.end_time_s


def bench_simulate(cfg: BenchConfig) -> Result:
    repeats = 3 if cfg.tiny else (5 if cfg.quick else 15)
    sim_s = sima_sim_speed()[1]
    steps = int(sim_s * 100.0) + 1
    got = repeat_interleaved({"sim": lambda: sima_sim_speed()[0],
                              "plant": lambda: plant_only_speed(steps, 100.0)}, repeats)
    res = Result([Row("simulate() SimA 100 Hz, sim s per wall s", got["sim"], "x",
                      got["plant"], "plant alone", at_least(2000.0, ">= 2000x"))])
    res.notes.append(f"simulate: SimA {sim_s:.2f} simulated s, median of {repeats}")
    return res
