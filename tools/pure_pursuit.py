"""The controller benchmark's baseline: a plain pure-pursuit way-point follower.

Written in the same style as the VFO controller and doing the same per-step output work (a
Status record updated in place, the same common-factor limit scaling), so the ratio compares
the laws. Standalone (only vfo_rt.core imports) so the benchmark can also compile a copy
with mypyc for a like-for-like what-if.
"""

from __future__ import annotations

import math
from math import atan2, hypot, isfinite, sin, sqrt

from vfo_rt.core.controller import LIMIT_NONE
from vfo_rt.core.vfo import Limits, scale_to_limits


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
