"""The unicycle model (1) and its exact solution for inputs held constant over a step.

State (theta_rad, x_m, y_m); inputs u1 (yaw rate, rad/s) and u2 (forward speed, m/s).
In MAVLink local NED terms x is north, y is east and theta is yaw.
"""

from __future__ import annotations

import math

# Below this |u1*dt| the arc is replaced by its Taylor expansion, which avoids 0/0.
_SMALL_TURN_RAD = 1e-6


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def step_exact(
    theta_rad: float, x_m: float, y_m: float, u1_radps: float, u2_mps: float, dt_s: float
) -> tuple[float, float, float]:
    """Advance the unicycle by dt_s with (u1, u2) held constant (zero-order hold).

    The motion is an arc of radius u2/u1 (a straight line when u1 = 0), so this is exact,
    not an approximation: the returned theta is not wrapped.
    """
    dth = u1_radps * dt_s
    th1 = theta_rad + dth
    if abs(dth) > _SMALL_TURN_RAD:
        r = u2_mps / u1_radps
        x1 = x_m + r * (math.sin(th1) - math.sin(theta_rad))
        y1 = y_m - r * (math.cos(th1) - math.cos(theta_rad))
    else:
        # sin/cos of the mid-heading: exact to O(dth^2) relative error.
        mid = theta_rad + 0.5 * dth
        d = u2_mps * dt_s
        x1 = x_m + d * math.cos(mid)
        y1 = y_m + d * math.sin(mid)
    return th1, x1, y1
