"""What one offline run of a mission says about it: the metrics `vfo-rt evaluate` reports.

The names are those of the predicted-path report (`Prediction`), so a table of runs and an
upload's prediction read alike. Pure numpy on the simulator's result; no I/O.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vfo_rt.core.planner import Plan
from vfo_rt.core.prediction import polyline_deviation
from vfo_rt.core.simulation import SimResult


@dataclass(frozen=True, slots=True)
class RunMetrics:
    complete: bool
    all_within_eps: bool  # every way-point passed inside its eps, and the end inside eps_N
    duration_s: float  # tau_N: the last way-point passed (nan if never)
    end_time_s: float  # completed (or the run gave up)
    path_length_m: float
    polyline_length_m: float  # start -> wp1 -> ... -> wpN
    max_dev_m: float  # largest distance of the path from the polyline
    max_dev_xy_m: tuple[float, float]  # where (x north, y east)
    max_dev_t_s: float  # when
    max_dev_segment: int  # on the way to which way-point (1..N)
    max_abs_u1_radps: float
    max_abs_u2_mps: float
    final_position_error_m: float
    final_orientation_error_rad: float


def path_length_m(xs_m: Sequence[float] | np.ndarray, ys_m: Sequence[float] | np.ndarray
                  ) -> float:
    x = np.asarray(xs_m, dtype=np.float64)
    y = np.asarray(ys_m, dtype=np.float64)
    return float(np.hypot(np.diff(x), np.diff(y)).sum())


def run_metrics(plan: Plan, start_xy_m: tuple[float, float], res: SimResult) -> RunMetrics:
    """Metrics of a run recorded with `simulate(..., record_path=True)`."""
    xs, ys = res.path_x_m, res.path_y_m
    x, y = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)  # once
    poly_x = [start_xy_m[0], *(w.x_m for w in plan.waypoints)]
    poly_y = [start_xy_m[1], *(w.y_m for w in plan.waypoints)]
    dev, k = polyline_deviation(x, y, poly_x, poly_y)
    t_dev = k / res.rate_hz
    # The segment driven at t: one past the way-points passed before t.
    pass_times = [p[2] for p in res.passed]
    segment = min(bisect_left(pass_times, t_dev) + 1, plan.n)
    passed = {p[0] for p in res.passed}
    last = plan.waypoints[-1]
    within = (len(passed) == plan.n and res.final_position_error_m <= last.eps_m)
    return RunMetrics(
        complete=res.complete,
        all_within_eps=within,
        duration_s=res.mission_time_s,
        end_time_s=res.end_time_s,
        path_length_m=path_length_m(x, y),
        polyline_length_m=path_length_m(poly_x, poly_y),
        max_dev_m=dev,
        max_dev_xy_m=(xs[k], ys[k]) if xs else (math.nan, math.nan),
        max_dev_t_s=t_dev,
        max_dev_segment=segment,
        max_abs_u1_radps=res.max_abs_u1_radps,
        max_abs_u2_mps=res.max_abs_u2_mps,
        final_position_error_m=res.final_position_error_m,
        final_orientation_error_rad=res.final_orientation_error_rad,
    )
