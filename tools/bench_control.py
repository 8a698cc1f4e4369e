"""The pure maths: controller step, planner, in-process simulation.

The controller's baseline is `PurePursuit`, a plain pure-pursuit follower written here in the
same style as the VFO controller and doing the same per-step output work (a Status record
updated in place, the same common-factor limit scaling), so the ratio compares the laws.
"""

from __future__ import annotations

import math
import time
import tracemalloc
from math import atan2, hypot, isfinite, sin, sqrt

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
from vfo_rt.controller import (
    LIMIT_NONE,
    ControllerConfig,
    Limits,
    VfoController,
    scale_to_limits,
)
from vfo_rt.planner import Waypoint, plan
from vfo_rt.simulation import simulate
from vfo_rt.unicycle import step_exact, wrap_pi

Pose = tuple[float, float, float, float]  # t, theta (wrapped), x, y


class PursuitStatus:
    """What the last pure-pursuit step saw and did (the counterpart of controller.Status)."""

    __slots__ = ("t_s", "segment", "alpha_rad", "curvature", "e_norm_m", "u1_radps", "u2_mps",
                 "limit", "final_stage", "complete", "passed", "_lx", "_ly", "_x", "_y")

    def __init__(self) -> None:
        self.t_s = 0.0
        self.segment = 1
        self.alpha_rad = self.curvature = self.e_norm_m = 0.0
        self.u1_radps = self.u2_mps = 0.0
        self.limit = LIMIT_NONE
        self.final_stage = self.complete = False
        self.passed: list[tuple[int, float]] = []
        self._lx = self._ly = self._x = self._y = 0.0


class PurePursuit:
    """Pure pursuit along the straight segments start -> way-point 1 -> ... -> way-point N.

    Lookahead point: the projection of the position on the active segment moved L along it,
    clamped to the segment's end; curvature 2 sin(alpha) / distance to that point; speed U2,
    slowed linearly over the last L to the final way-point; way-point i is passed within eps
    or once the projection is beyond it.
    """

    def __init__(self, start_xy: tuple[float, float], waypoints: list[tuple[float, float]],
                 lookahead_m: float, u2_mps: float, eps_m: float, limits: Limits) -> None:
        self._pts = [start_xy, *waypoints]
        self._n = len(waypoints)
        self._lookahead = lookahead_m
        self._u2 = u2_mps
        self._eps = eps_m
        self._wmax = limits.omega_max_radps
        self._vmax = limits.v_max_mps
        self._wheel_max = limits.wheel_speed_max_mps if limits.wheel_active else 0.0
        self._half_track = 0.5 * limits.track_width_m
        self.status = PursuitStatus()
        self._i = 1
        self._t0: float | None = None

    def step(self, t_s: float, theta_rad: float, x_m: float, y_m: float) -> tuple[float, float]:
        st = self.status
        if not (isfinite(theta_rad) and isfinite(x_m) and isfinite(y_m)):
            st.u1_radps = st.u2_mps = 0.0
            return 0.0, 0.0
        if self._t0 is None:
            self._t0 = t_s
        st.t_s = t_s
        if st.final_stage:
            return self._limit(0.0, 0.0)
        i = self._i
        ax, ay = self._pts[i - 1]
        bx, by = self._pts[i]
        dx = bx - ax
        dy = by - ay
        d2 = dx * dx + dy * dy
        proj = ((x_m - ax) * dx + (y_m - ay) * dy) / d2
        ne = hypot(bx - x_m, by - y_m)
        while ne <= self._eps or proj >= 1.0:  # way-point i passed
            st.passed.append((i, t_s - self._t0))
            if i >= self._n:
                st.final_stage = st.complete = True
                st.e_norm_m = ne
                return self._limit(0.0, 0.0)
            i += 1
            self._i = st.segment = i
            ax, ay = bx, by
            bx, by = self._pts[i]
            dx = bx - ax
            dy = by - ay
            d2 = dx * dx + dy * dy
            proj = ((x_m - ax) * dx + (y_m - ay) * dy) / d2
            ne = hypot(bx - x_m, by - y_m)
        s = proj + self._lookahead / sqrt(d2)
        if s >= 1.0:
            lx, ly = bx, by
        else:
            if s < 0.0:
                s = 0.0
            lx = ax + s * dx
            ly = ay + s * dy
        px = lx - x_m
        py = ly - y_m
        alpha = atan2(py, px) - theta_rad
        if alpha > math.pi:
            alpha -= 2.0 * math.pi
        elif alpha < -math.pi:
            alpha += 2.0 * math.pi
        kappa = 2.0 * sin(alpha) / hypot(px, py)  # 2 sin(alpha) / L
        u2 = self._u2
        if i == self._n and ne < self._lookahead:
            u2 *= ne / self._lookahead
        st.alpha_rad = alpha
        st.curvature = kappa
        st.e_norm_m = ne
        st._lx = lx
        st._ly = ly
        st._x = x_m
        st._y = y_m
        return self._limit(u2 * kappa, u2)

    def _limit(self, u1: float, u2: float) -> tuple[float, float]:
        u1, u2, which = scale_to_limits(u1, u2, self._wmax, self._vmax, self._half_track,
                                        self._wheel_max)
        st = self.status
        st.limit = which
        st.u1_radps = u1
        st.u2_mps = u2
        return u1, u2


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

    def vfo() -> float:
        return _time_steps(lambda: VfoController(p, ccfg), poses)

    def pursuit() -> float:
        return _time_steps(lambda: PurePursuit(start, wps, 0.3, 0.4, eps, limits), poses)

    repeats = 3 if cfg.tiny else (9 if cfg.quick else 31)
    got = repeat_interleaved({"vfo": vfo, "pp": pursuit}, repeats)
    target = Target("<= 3000 ns and <= baseline", lambda v, b: v <= 3000.0 and b is not None
                    and v <= b)
    res = Result([Row("controller.step (SimA poses, w_max 2, status)", got["vfo"], "ns",
                      got["pp"], "pure pursuit", target)])
    res.notes.append(f"controller.step: {len(poses)} SimA poses (100 Hz), CPU time per step, "
                     f"median of {repeats} interleaved runs")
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
