"""Rover plants: the ideal unicycle and a differential drive with wheel limits and lag.

Both keep the pose (theta, x, y) in local NED (x north, y east, theta yaw, unwrapped) and take
the command (u1 = yaw rate rad/s, u2 = forward speed m/s) held over one step. `step` returns the
(u1, u2) actually applied, which is what the trajectory log records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from vfo_rt.core.unicycle import step_exact


class Plant(Protocol):
    theta: float
    x: float
    y: float
    u1: float  # yaw rate applied over the last step, rad/s
    u2: float  # forward speed applied over the last step, m/s

    def step(self, u1_cmd: float, u2_cmd: float, dt_s: float) -> tuple[float, float]: ...


class IdealPlant:
    """The unicycle itself: the command is applied instantly and exactly."""

    def __init__(self, theta: float = 0.0, x: float = 0.0, y: float = 0.0) -> None:
        self.theta, self.x, self.y = theta, x, y
        self.u1 = self.u2 = 0.0

    def step(self, u1_cmd: float, u2_cmd: float, dt_s: float) -> tuple[float, float]:
        self.u1, self.u2 = u1_cmd, u2_cmd
        self.theta, self.x, self.y = step_exact(self.theta, self.x, self.y, u1_cmd, u2_cmd, dt_s)
        return self.u1, self.u2


@dataclass(frozen=True, slots=True)
class DiffDriveParams:
    track_width_m: float = 0.5
    wheel_radius_m: float = 0.1
    wheel_max_radps: float = 20.0  # |wheel angular speed| limit
    wheel_tau_s: float = 0.05  # first-order lag time constant; 0 = none
    accel_max_radps2: float = math.inf  # |wheel angular acceleration| limit
    # Over the limit: "scale" shrinks both wheels by one factor (keeps the curvature, as a
    # steering-first mixer would); "clip" clamps each wheel alone (a hard turn may be lost).
    saturation: str = "scale"

    def __post_init__(self) -> None:
        for name in ("track_width_m", "wheel_radius_m", "wheel_max_radps", "accel_max_radps2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        if not self.wheel_tau_s >= 0.0:
            raise ValueError("wheel_tau_s must be >= 0")
        if self.saturation not in ("scale", "clip"):
            raise ValueError("saturation must be 'scale' or 'clip'")


class DiffDrivePlant:
    """(v, w) -> wheel speeds, clamped, lagged and rate-limited -> (v, w) -> exact unicycle step.

    NED yaw is positive clockwise seen from above, so a positive yaw rate (right turn) needs the
    left wheel faster: left = (v + w*W/2)/r, right = (v - w*W/2)/r.
    """

    def __init__(
        self, params: DiffDriveParams, theta: float = 0.0, x: float = 0.0, y: float = 0.0
    ) -> None:
        self.p = params
        self.theta, self.x, self.y = theta, x, y
        self.left = self.right = 0.0  # wheel angular speeds, rad/s
        self.u1 = self.u2 = 0.0

    def wheel_commands(self, u1_cmd: float, u2_cmd: float) -> tuple[float, float]:
        """Commanded wheel speeds, limited to the maximum as `saturation` says."""
        p, half = self.p, 0.5 * self.p.track_width_m
        lim = p.wheel_max_radps
        left = (u2_cmd + u1_cmd * half) / p.wheel_radius_m
        right = (u2_cmd - u1_cmd * half) / p.wheel_radius_m
        if p.saturation == "clip":
            return max(-lim, min(lim, left)), max(-lim, min(lim, right))
        peak = max(abs(left), abs(right))
        k = 1.0 if peak <= lim else lim / peak
        return left * k, right * k

    def _track(self, current: float, target: float, dt_s: float) -> float:
        p = self.p
        # Exact discretisation of the first-order lag over dt.
        alpha = 1.0 if p.wheel_tau_s == 0.0 else -math.expm1(-dt_s / p.wheel_tau_s)
        dw = (target - current) * alpha
        dmax = p.accel_max_radps2 * dt_s
        return current + max(-dmax, min(dmax, dw))

    def step(self, u1_cmd: float, u2_cmd: float, dt_s: float) -> tuple[float, float]:
        p = self.p
        cl, cr = self.wheel_commands(u1_cmd, u2_cmd)
        self.left = self._track(self.left, cl, dt_s)
        self.right = self._track(self.right, cr, dt_s)
        # The end-of-step wheel speeds are held over the step: first order in dt against the lag.
        self.u2 = 0.5 * p.wheel_radius_m * (self.left + self.right)
        self.u1 = p.wheel_radius_m * (self.left - self.right) / p.track_width_m
        self.theta, self.x, self.y = step_exact(self.theta, self.x, self.y, self.u1, self.u2, dt_s)
        return self.u1, self.u2
