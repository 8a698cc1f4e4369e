"""The predicted path: a mission driven offline before the wheels turn, and what it says.

`predict` runs `simulation.simulate(record=True)` and measures the run against the polyline
start -> way-point 1 -> ... -> way-point N (the straight segments the operator drew): duration,
path length, the largest distance from the polyline and where it happens, the largest commands.
`polyline_deviation` is that distance for every path point at once (numpy).

The plant: the service does not know the real vehicle, only what its parameters say. With a lag
(VFO_LAG_TAU > 0) it predicts on `LagPlant`, a unicycle whose yaw rate and speed follow the
commands through a first-order lag of that time constant; otherwise on the ideal unicycle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vfo_rt.core.planner import Plan
from vfo_rt.core.plant import IdealPlant, Plant
from vfo_rt.core.simulation import simulate
from vfo_rt.core.unicycle import step_exact
from vfo_rt.core.vfo import ControllerConfig

MAX_PATH_POINTS = 2000  # the path kept in a Prediction (decimated beyond)
# Longest prediction by default, in control steps: about 0.2 s of CPU in pure Python, so an
# upload is answered in time however long the mission (beyond, it is predicted in part).
MAX_PREDICT_STEPS = 30_000


@dataclass(frozen=True)
class Prediction:
    complete: bool
    all_within_eps: bool  # every way-point passed (within its epsilon)
    duration_s: float  # the mission completed (or the run gave up)
    path_length_m: float
    polyline_length_m: float
    max_dev_m: float  # largest distance of the path from the polyline
    max_dev_xy_m: tuple[float, float]  # where (x north, y east)
    max_dev_t_s: float  # when
    max_dev_segment: int  # the plan's active segment then (way-point i ends segment i)
    max_abs_u1_radps: float
    max_abs_u2_mps: float
    final_position_error_m: float
    final_orientation_error_rad: float
    path_x_m: tuple[float, ...]  # the predicted path, decimated to MAX_PATH_POINTS
    path_y_m: tuple[float, ...]

    @property
    def length_ratio(self) -> float:
        """Path length over polyline length (1.12 = 12 % longer)."""
        return self.path_length_m / self.polyline_length_m if self.polyline_length_m > 0 else 1.0


class LagPlant:
    """A unicycle whose yaw rate and speed follow the commands through a first-order lag of
    time constant tau_s (exact discretisation), the rates at the end of a step held over it:
    what VFO_LAG_TAU says of the vehicle, and all the prediction assumes."""

    def __init__(self, tau_s: float, theta: float = 0.0, x: float = 0.0, y: float = 0.0) -> None:
        if not tau_s > 0.0:
            raise ValueError("tau_s must be > 0")
        self.tau_s = tau_s
        self.theta, self.x, self.y = theta, x, y
        self.u1 = self.u2 = 0.0

    def step(self, u1_cmd: float, u2_cmd: float, dt_s: float) -> tuple[float, float]:
        a = -math.expm1(-dt_s / self.tau_s)
        self.u1 += (u1_cmd - self.u1) * a
        self.u2 += (u2_cmd - self.u2) * a
        self.theta, self.x, self.y = step_exact(self.theta, self.x, self.y, self.u1, self.u2, dt_s)
        return self.u1, self.u2


def model_plant(lag_tau_s: float, start_pose: tuple[float, float, float]) -> Plant:
    """The plant the parameters describe: LagPlant(VFO_LAG_TAU), or ideal when it is 0."""
    if lag_tau_s > 0.0:
        return LagPlant(lag_tau_s, *start_pose)
    return IdealPlant(*start_pose)


def polyline_deviation(
    xs_m: Sequence[float] | np.ndarray,
    ys_m: Sequence[float] | np.ndarray,
    poly_x_m: Sequence[float] | np.ndarray,
    poly_y_m: Sequence[float] | np.ndarray,
) -> tuple[float, int]:
    """(largest distance of the points from the polyline, index of that point); (0, -1) for
    no points. The distance of a point is its minimum over the polyline's segments."""
    d = point_distances(xs_m, ys_m, poly_x_m, poly_y_m)
    if d.size == 0:
        return 0.0, -1
    k = int(np.argmax(d))
    return float(d[k]), k


# Long polylines: the path in blocks of points, each checked against the segments that can
# be nearest to some point of it (see _blocked_sq); below this many segments, every segment
# over the whole path costs less.
BLOCKED_FROM_SEGMENTS = 128
BLOCK_POINTS = 512
FIRST_SEGMENTS = 8  # measured first, to bound the block's distances
CHUNK_SEGMENTS = 512


def _blocked_sq(x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """Squared distance of every point to the polyline, the same floats as _each_segment_sq
    (each point-segment pair goes through the same operations, and a minimum is exact), in
    O(points x nearby segments). Finite coordinates only.

    A segment lies inside its bounding box and a block's points inside theirs, so the gap
    between the two boxes bounds that segment's distance to any point of the block from below.
    The block is first measured against the few segments with the smallest gaps; a segment
    whose gap exceeds the block's largest distance so far cannot lower any of its points'."""
    x0, y0 = vx[:-1], vy[:-1]
    dx, dy = vx[1:] - x0, vy[1:] - y0
    ll = dx * dx + dy * dy
    sx0, sx1 = np.minimum(x0, vx[1:]), np.maximum(x0, vx[1:])
    sy0, sy1 = np.minimum(y0, vy[1:]), np.maximum(y0, vy[1:])
    scale = max(float(np.abs(x).max()), float(np.abs(y).max()), float(np.abs(vx).max()),
                float(np.abs(vy).max()), 1.0)
    tol = 1e-9 * scale * scale  # far above the few ulps a squared distance can be off by
    out = np.empty(x.shape)
    for a in range(0, x.size, BLOCK_POINTS):
        bx, by = x[a:a + BLOCK_POINTS], y[a:a + BLOCK_POINTS]
        gx = np.maximum(np.maximum(sx0 - bx.max(), bx.min() - sx1), 0.0)
        gy = np.maximum(np.maximum(sy0 - by.max(), by.min() - sy1), 0.0)
        gap = gx * gx + gy * gy  # a lower bound of each segment's squared distance
        near = np.argpartition(gap, FIRST_SEGMENTS - 1)[:FIRST_SEGMENTS]
        best = _pair_sq(bx, by, x0[near], y0[near], dx[near], dy[near], ll[near])
        cand = np.flatnonzero(gap <= best.max() + tol)  # tol: what rounding could take off
        for c in range(0, cand.size, CHUNK_SEGMENTS):  # bounded temporaries
            k = cand[c:c + CHUNK_SEGMENTS]
            np.minimum(best, _pair_sq(bx, by, x0[k], y0[k], dx[k], dy[k], ll[k]), out=best)
        out[a:a + BLOCK_POINTS] = best
    return out


def _pair_sq(bx: np.ndarray, by: np.ndarray, x0: np.ndarray, y0: np.ndarray, dx: np.ndarray,
             dy: np.ndarray, ll: np.ndarray) -> np.ndarray:
    """min over the given segments of the squared point-segment distance, per point, by the
    operations of point_distances' loop (a zero-length segment: the distance to its point)."""
    ex = bx[:, None] - x0
    ey = by[:, None] - y0
    t = ex * dx
    t += ey * dy
    proj = ll > 0.0
    np.divide(t, ll, out=t, where=proj)
    np.clip(t, 0.0, 1.0, out=t)
    t[:, ~proj] = 0.0
    ex -= t * dx
    ey -= t * dy
    ex *= ex
    ex += ey * ey
    return np.asarray(ex.min(axis=1))


def point_distances(
    xs_m: Sequence[float] | np.ndarray,
    ys_m: Sequence[float] | np.ndarray,
    poly_x_m: Sequence[float] | np.ndarray,
    poly_y_m: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Distance of every point to the polyline (min over its segments), as an array."""
    x = np.asarray(xs_m, dtype=np.float64)
    y = np.asarray(ys_m, dtype=np.float64)
    vx = [float(v) for v in poly_x_m]
    vy = [float(v) for v in poly_y_m]
    if not vx:
        raise ValueError("the polyline has no vertex")
    if len(vx) == 1:  # a single point: a segment of length 0
        vx, vy = vx * 2, vy * 2
    if (len(vx) - 1 > BLOCKED_FROM_SEGMENTS and x.size > BLOCK_POINTS
            and np.isfinite(x).all() and np.isfinite(y).all()
            and all(map(math.isfinite, vx)) and all(map(math.isfinite, vy))):
        return np.asarray(np.sqrt(_blocked_sq(x, y, np.array(vx), np.array(vy))))
    return np.asarray(np.sqrt(_each_segment_sq(x, y, vx, vy)))


def _each_segment_sq(x: np.ndarray, y: np.ndarray, vx: list[float], vy: list[float]
                     ) -> np.ndarray:
    """Squared distance of every point to the polyline, every segment over every point."""
    # One segment at a time over the whole path, in place: a points x segments array is
    # several times slower (its temporaries leave the cache).
    best = np.full(x.shape, np.inf)
    ex, ey, t = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    for k in range(len(vx) - 1):
        x0, y0, x1, y1 = vx[k], vy[k], vx[k + 1], vy[k + 1]
        dx, dy = x1 - x0, y1 - y0
        ll = dx * dx + dy * dy
        np.subtract(x, x0, out=ex)
        np.subtract(y, y0, out=ey)
        if ll > 0.0:  # else a point: the distance to it
            np.multiply(ex, dx, out=t)
            t += ey * dy
            t /= ll
            np.clip(t, 0.0, 1.0, out=t)
            ex -= t * dx
            ey -= t * dy
        np.multiply(ex, ex, out=ex)
        ex += ey * ey
        np.minimum(best, ex, out=best)
    return best


def plan_polyline(plan: Plan, start_xy: tuple[float, float], segment: int = 1
                  ) -> tuple[list[float], list[float]]:
    """start -> way-point `segment` -> ... -> way-point N: the straight segments driven."""
    wps = plan.waypoints[segment - 1:]
    xs = [start_xy[0]] + [w.x_m for w in wps]
    ys = [start_xy[1]] + [w.y_m for w in wps]
    return xs, ys


@dataclass(frozen=True)
class SegmentStats:
    """Per segment of the plan (index i-1): the largest distance from the polyline and the
    path length while it was the active one (what corridor shaping tunes)."""

    max_dev_m: tuple[float, ...]
    length_m: tuple[float, ...]


def predict(
    plan: Plan,
    config: ControllerConfig,
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rate_hz: float = 50.0,
    plant: Plant | None = None,
    t_max_s: float | None = None,
    segment: int = 1,
) -> Prediction:
    """Drive `plan` offline from start_pose (theta, x, y) and measure the run. plant None: the
    one config.lag_tau_s describes (model_plant). t_max_s None: 3x the plan's bound (44) plus a
    minute, at most MAX_PREDICT_STEPS periods: the prediction ends in bounded time (a run that
    has not completed by then is `complete=False`)."""
    return predict_segments(plan, config, start_pose, rate_hz, plant, t_max_s, segment)[0]


def predict_segments(
    plan: Plan,
    config: ControllerConfig,
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rate_hz: float = 50.0,
    plant: Plant | None = None,
    t_max_s: float | None = None,
    segment: int = 1,
) -> tuple[Prediction, SegmentStats]:
    """predict() and the per-segment figures of the same run. segment: the run starts toward
    that way-point (a mission changed under way); the polyline then starts there too."""
    if plant is None:
        plant = model_plant(config.lag_tau_s, start_pose)
    if t_max_s is None:
        bound = plan.predicted_duration_s
        t_max_s = min(60.0 + 3.0 * (bound if bound is not None else 600.0),
                      MAX_PREDICT_STEPS / rate_hz)
    res = simulate(plan, config, start_pose=start_pose, rate_hz=rate_hz, t_max_s=t_max_s,
                   record=True, plant=plant, segment=segment)
    tr = res.trace
    x = np.asarray(tr["x"], dtype=float)
    y = np.asarray(tr["y"], dtype=float)
    seg = np.asarray(tr["segment"], dtype=np.int64)
    poly_x, poly_y = plan_polyline(plan, (start_pose[1], start_pose[2]), segment)
    dist = point_distances(x, y, poly_x, poly_y)
    k = int(np.argmax(dist)) if dist.size else -1
    dev = float(dist[k]) if k >= 0 else 0.0
    steps = np.hypot(np.diff(x), np.diff(y))
    seg_dev = np.zeros(plan.n)
    seg_len = np.zeros(plan.n)
    if dist.size:
        np.maximum.at(seg_dev, seg - 1, dist)
        np.add.at(seg_len, seg[:-1] - 1, steps)
    step = max(1, math.ceil(x.size / MAX_PATH_POINTS))
    keep_x, keep_y = x[::step], y[::step]
    if x.size and (x.size - 1) % step:  # always keep the last point
        keep_x, keep_y = np.append(keep_x, x[-1]), np.append(keep_y, y[-1])
    poly_len = float(np.hypot(np.diff(poly_x), np.diff(poly_y)).sum())
    pred = Prediction(
        complete=res.complete,
        all_within_eps=len({p[0] for p in res.passed}) == plan.n - segment + 1,
        duration_s=res.end_time_s,
        path_length_m=float(steps.sum()),
        polyline_length_m=poly_len,
        max_dev_m=dev,
        max_dev_xy_m=(float(x[k]), float(y[k])) if k >= 0 else (start_pose[1], start_pose[2]),
        max_dev_t_s=float(tr["t"][k]) if k >= 0 else 0.0,
        max_dev_segment=int(seg[k]) if k >= 0 else 1,
        max_abs_u1_radps=res.max_abs_u1_radps,
        max_abs_u2_mps=res.max_abs_u2_mps,
        final_position_error_m=res.final_position_error_m,
        final_orientation_error_rad=res.final_orientation_error_rad,
        path_x_m=tuple(float(v) for v in keep_x),
        path_y_m=tuple(float(v) for v in keep_y),
    )
    stats = SegmentStats(tuple(float(v) for v in seg_dev), tuple(float(v) for v in seg_len))
    return pred, stats
