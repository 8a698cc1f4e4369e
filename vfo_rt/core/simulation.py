"""Offline closed loop: the controller and a plant (vfo_rt.core.plant, the same models the
simulator `vfo-sim` runs) over each period, optionally seen through the same odometry sensor.

No MAVLink, no clock: the fastest way to try a mission, and the reference the end-to-end runs
are compared with. One period is what a lockstep run does: sample the pose, step the
controller on the sample (if one came through), hold its command over the period.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from vfo_rt.core.planner import Plan
from vfo_rt.core.plant import IdealPlant, Plant
from vfo_rt.core.sensor import OdometrySensor
from vfo_rt.core.unicycle import wrap_pi
from vfo_rt.core.vfo import ControllerConfig, VfoController


@dataclass
class SimResult:
    rate_hz: float
    passed: list[tuple[int, int, float]]  # (way-point i, seq, time s)
    complete: bool
    mission_time_s: float  # time the last way-point was passed (tau_N); nan if never
    end_time_s: float  # time the mission completed (or the run stopped)
    final_pose: tuple[float, float, float]  # theta (wrapped), x, y
    final_position_error_m: float
    final_orientation_error_rad: float
    max_abs_u1_radps: float
    max_abs_u2_mps: float
    # Per step (when recorded): t, theta (unwrapped), x, y, u1, u2, segment, theta_a, ||e||, limit
    trace: dict[str, list[float]] = field(default_factory=dict)
    # The pose's x, y at every step (record or record_path): the trace's x and y, alone.
    path_x_m: list[float] = field(default_factory=list)
    path_y_m: list[float] = field(default_factory=list)


TRACE_KEYS = ("t", "theta", "x", "y", "u1", "u2", "segment", "theta_a", "e_norm", "limit")


def simulate(
    plan: Plan,
    config: ControllerConfig | None = None,
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rate_hz: float = 100.0,
    t_max_s: float = 600.0,
    record: bool = False,
    settle_s: float = 0.0,
    plant: Plant | None = None,
    sensor: OdometrySensor | None = None,
    record_path: bool = False,
    segment: int = 1,
) -> SimResult:
    """Run the mission from start_pose (theta, x, y) until it completes (plus settle_s) or
    t_max_s. The plant (default: the ideal unicycle at start_pose; a given plant starts where
    it is) sees each command held for one period; the controller sees the true pose, or the
    sensor's samples (noise, delay, drops) when one is given. record_path keeps only the
    path (x, y per step), for the metrics of many runs. segment: start toward that way-point
    (1..N), as a mission changed under way continues toward its current item."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    ctl = VfoController(plan, config)
    if segment != 1:
        ctl.reset(segment)
    st = ctl.status
    dt = 1.0 / rate_hz
    if plant is None:
        plant = IdealPlant(*start_pose)
    period_ms = round(1000.0 * dt)
    u1 = u2 = 0.0
    trace: dict[str, list[float]] = {k: [] for k in TRACE_KEYS} if record else {}
    path_x: list[float] = trace["x"] if record else []
    path_y: list[float] = trace["y"] if record else []
    keep_path = record_path and not record
    max_u1 = max_u2 = 0.0
    k = 0
    n_steps = int(math.ceil(t_max_s * rate_hz))
    done_at: float | None = None
    t = 0.0
    while k <= n_steps:
        t = k * dt
        th, x, y = plant.theta, plant.x, plant.y
        if sensor is None:
            u1, u2 = ctl.step(t, wrap_pi(th), x, y)
        else:  # a dropped or delayed sample: the last command is held, as the vehicle does
            smp = sensor.sample(k * period_ms, th, x, y, plant.u2, plant.u1)
            if smp is not None:
                u1, u2 = ctl.step(smp.t_ms * 1e-3, wrap_pi(smp.theta), smp.x, smp.y)
        if record:
            for key, v in zip(
                TRACE_KEYS,
                (t, th, x, y, u1, u2, st.segment, st.theta_a_rad, st.e_norm_m, st.limit),
                strict=True,
            ):
                trace[key].append(v)
        elif keep_path:
            path_x.append(x)
            path_y.append(y)
        a1, a2 = abs(u1), abs(u2)
        if a1 > max_u1:
            max_u1 = a1
        if a2 > max_u2:
            max_u2 = a2
        if st.complete and done_at is None:
            done_at = t
        if done_at is not None and t >= done_at + settle_s:
            break
        plant.step(u1, u2, dt)
        k += 1
    th, x, y = plant.theta, plant.x, plant.y
    last = plan.waypoints[-1]
    n = plan.n
    tau_n = next((p[2] for p in st.passed if p[0] == n), math.nan)
    err_th = wrap_pi(plan.theta_rad[-1] - th)
    return SimResult(
        rate_hz=rate_hz,
        passed=list(st.passed),
        complete=st.complete,
        mission_time_s=tau_n,
        end_time_s=t,
        final_pose=(wrap_pi(th), x, y),
        final_position_error_m=math.hypot(last.x_m - x, last.y_m - y),
        final_orientation_error_rad=err_th,
        max_abs_u1_radps=max_u1,
        max_abs_u2_mps=max_u2,
        trace=trace,
        path_x_m=path_x,
        path_y_m=path_y,
    )
