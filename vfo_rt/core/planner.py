"""VFO motion planning, the paper's S0-S7 (eqs. 19-25), and the segment-time bound (42)-(44).

Pure maths over floats: no I/O, no clock. Way-point i (1..N) ends segment i, which runs from
way-point i-1. The planner fixes the orientations theta_t1 .. theta_t(N-1) backwards from the
user's final orientation theta_tN, each on the branch nearest its neighbour (Atan2c).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

TWO_PI = 2.0 * math.pi


class VfoInputError(ValueError):
    """Input the method cannot take. `item` is the 1-based way-point (None: a global setting)
    and `rule` names the condition it breaks."""

    def __init__(self, item: int | None, rule: str, detail: str = "") -> None:
        self.item = item
        self.rule = rule
        where = "mission" if item is None else f"way-point {item}"
        super().__init__(f"{where}: {rule}" + (f" ({detail})" if detail else ""))


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A way-point position and the settings of the segment that ends at it."""

    x_m: float
    y_m: float
    sgn: int = 1  # +1: approach it driving forward, -1: backward (sgnU2_i)
    eps_m: float = 0.005  # acceptance radius epsilon_i
    u2_mps: float = 0.4  # cruise speed U2 on this segment
    seq: int = -1  # mission item seq it came from (-1: none)


@dataclass(frozen=True, slots=True)
class Plan:
    waypoints: tuple[Waypoint, ...]  # way-points 1..N
    theta_rad: tuple[float, ...]  # theta_t1 .. theta_tN (index i-1)
    kp: float
    eta: float
    t_hat_s: tuple[float | None, ...]  # bound (44) per segment; None where the start is unknown
    start_xy: tuple[float, float] | None
    # eta of each segment (index i-1), when they differ (corridor shaping, VFO_AUTO_ETA);
    # None: `eta` on every segment.
    etas: tuple[float, ...] | None = None

    def eta_of(self, i: int) -> float:
        """eta of segment i (1..N)."""
        return self.eta if self.etas is None else self.etas[i - 1]

    @property
    def n(self) -> int:
        return len(self.waypoints)

    @property
    def predicted_duration_s(self) -> float | None:
        """Sum of the segment bounds (44) with gamma = 0; None when segment 1's start is unknown."""
        if any(t is None for t in self.t_hat_s):
            return None
        return float(sum(self.t_hat_s))  # type: ignore[arg-type]


def atan2c(y: float, x: float, near_rad: float) -> float:
    """Four-quadrant arctangent on the branch nearest `near_rad` (the paper's Atan2c)."""
    a = math.atan2(y, x)
    return a + TWO_PI * round((near_rad - a) / TWO_PI)


def check_gains(kp: float, eta: float, k1: float | None = None) -> None:
    if not (math.isfinite(kp) and kp > 0.0):
        raise VfoInputError(None, "kp must be > 0", f"kp={kp}")
    if not (math.isfinite(eta) and 0.0 < eta < kp):
        raise VfoInputError(None, "eta must be in (0, kp)", f"eta={eta}, kp={kp}")
    if k1 is not None and not (math.isfinite(k1) and k1 > 0.0):
        raise VfoInputError(None, "k1 must be > 0", f"k1={k1}")


def _check_waypoints(wps: Sequence[Waypoint], start_xy: tuple[float, float] | None) -> None:
    if len(wps) < 1:
        raise VfoInputError(None, "N must be >= 1", "no way-points")
    px = py = None
    if start_xy is not None:
        px, py = start_xy
        if not (math.isfinite(px) and math.isfinite(py)):
            raise VfoInputError(0, "position must be finite", f"start=({px}, {py})")
    for i, w in enumerate(wps, start=1):
        if not (math.isfinite(w.x_m) and math.isfinite(w.y_m)):
            raise VfoInputError(i, "position must be finite", f"({w.x_m}, {w.y_m})")
        if w.sgn not in (1, -1):
            raise VfoInputError(i, "sgnU2 must be +1 or -1", f"sgn={w.sgn}")
        if not (math.isfinite(w.eps_m) and w.eps_m > 0.0):
            raise VfoInputError(i, "epsilon must be > 0", f"eps={w.eps_m}")
        if not (math.isfinite(w.u2_mps) and w.u2_mps > 0.0):
            raise VfoInputError(i, "U2 must be > 0", f"U2={w.u2_mps}")
        if i > 1 and w.x_m == px and w.y_m == py:
            raise VfoInputError(i, "coincides with the previous way-point", "||e_i|| = 0")
        px, py = w.x_m, w.y_m


def plan_orientations(
    xs: Sequence[float],
    ys: Sequence[float],
    sgns: Sequence[int],
    theta_final_rad: float,
    kp: float,
    eta: float,
    etas: Sequence[float] | None = None,
) -> list[float]:
    """theta_t1 .. theta_tN for way-point positions 1..N (S0-S7). No validation: see plan().
    etas: each segment's eta (index i-1) instead of `eta` on all."""
    n = len(xs)
    theta = [0.0] * n
    th = theta_final_rad
    theta[n - 1] = th
    atan2, cos, sin, hypot = math.atan2, math.cos, math.sin, math.hypot
    for i in range(n - 1, 0, -1):  # python index i is way-point i+1; computes theta of i
        ex = xs[i] - xs[i - 1]
        ey = ys[i] - ys[i - 1]
        s = sgns[i]
        k = (eta if etas is None else etas[i]) * s * hypot(ex, ey)
        hx = kp * ex - k * cos(th)
        hy = kp * ey - k * sin(th)
        a = atan2(s * hy, s * hx)
        th = a + TWO_PI * round((th - a) / TWO_PI)
        theta[i - 1] = th
    return theta


def segment_bound_s(length_m: float, u2_mps: float, kp: float, eta: float) -> float:
    """T-hat of (44) with gamma_im = 0: (2/c) sqrt(V), V = ||e||^2/2, c = sqrt(2) U2 (kp-eta)/(kp+eta)."""
    c = math.sqrt(2.0) * u2_mps * (kp - eta) / (kp + eta)
    return (2.0 / c) * math.sqrt(0.5 * length_m * length_m)


def plan(
    waypoints: Sequence[Waypoint],
    theta_final_rad: float,
    kp: float,
    eta: float,
    start_xy: tuple[float, float] | None = None,
    etas: Sequence[float] | None = None,
) -> Plan:
    """Validate the task and plan it. Raises VfoInputError naming the item and the rule.
    etas: a per-segment eta (each in (0, kp)); None: `eta` on every segment."""
    wps = tuple(waypoints)
    check_gains(kp, eta)
    seg_etas = None if etas is None else tuple(float(e) for e in etas)
    if seg_etas is not None:
        if len(seg_etas) != len(wps):
            raise VfoInputError(None, "one eta per segment", f"{len(seg_etas)} for {len(wps)}")
        for e in seg_etas:
            check_gains(kp, e)
    if not math.isfinite(theta_final_rad):
        raise VfoInputError(len(wps) or None, "final orientation must be finite")
    _check_waypoints(wps, start_xy)
    xs = [w.x_m for w in wps]
    ys = [w.y_m for w in wps]
    theta = plan_orientations(xs, ys, [w.sgn for w in wps], theta_final_rad, kp, eta, seg_etas)
    t_hat: list[float | None] = []
    prev = start_xy
    for i, w in enumerate(wps):
        if prev is None:
            t_hat.append(None)
        else:
            d = math.hypot(w.x_m - prev[0], w.y_m - prev[1])
            t_hat.append(segment_bound_s(d, w.u2_mps, kp, eta if seg_etas is None else seg_etas[i]))
        prev = (w.x_m, w.y_m)
    return Plan(wps, tuple(theta), kp, eta, tuple(t_hat), start_xy, seg_etas)
