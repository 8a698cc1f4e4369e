"""Arriving at the final pose and staying there: the settle test and the lag-aware speed.

Pure maths: no I/O, no clock. The controller's final stage uses both (controller.py).
"""

from __future__ import annotations

from collections import deque
from math import hypot, sqrt


def arrival_speed(u2_mps: float, a_dec_mps2: float, lag_tau_s: float, dist_m: float) -> float:
    """The highest speed, at most u2_mps, from which a plant that follows the command with a
    first-order lag of lag_tau_s and then decelerates at a_dec_mps2 stops within dist_m.

    Stopping from v takes about v tau (the lag's dead distance) + v^2 / (2 a), so
    v = sqrt((a tau)^2 + 2 a d) - a tau; tau = 0 gives the plain sqrt(2 a d)."""
    if dist_m <= 0.0:
        return 0.0
    at = a_dec_mps2 * lag_tau_s
    v = sqrt(at * at + 2.0 * a_dec_mps2 * dist_m) - at
    return v if v < u2_mps else u2_mps


def lag_gain(gain: float, lag_tau_s: float) -> float:
    """A proportional gain for a plant with a first-order lag tau, used on the error predicted
    tau ahead (e - tau * rate): the loop tau s^2 + (1 + k tau) s + k is critically damped at
    k = 1 / tau and never rings; beyond, the unmodelled limits (acceleration) would."""
    if lag_tau_s <= 0.0:
        return gain
    k = 1.0 / lag_tau_s
    return k if k < gain else gain


# The final stage's loops put their double pole this many times further left than 1/tau,
# with the gain raised to at most LAG_GAIN_RAISE times the user's (a higher gain rings at the
# control rate on a rover that lags less). Measured on the sluggish plant (tau 0.2 s): this
# cuts the settle after a spinning arrival by ~0.5 s against factor 1 (k = 1/tau).
LAG_POLE_FACTOR = 2.0
LAG_GAIN_RAISE = 2.0
# During tracking the law sees the position predicted one lag ahead, but never moved by more
# than this fraction of the distance to the target: near a way-point a full prediction would
# steer a point ahead of the rover into the disc while the rover itself misses it.
LOOKAHEAD_MAX_FRACTION = 0.5


def lag_pd_gains(gain: float, lag_tau_s: float, factor: float = LAG_POLE_FACTOR
                 ) -> tuple[float, float]:
    """(k, c) for u = k (e - c rate) on a plant with a first-order lag tau: k = factor^2 / tau
    but at most LAG_GAIN_RAISE * gain, and c so that the loop tau s^2 + (1 + k c) s + k has a
    double pole (critically damped, no ringing), at -factor / tau when the cap does not bind.
    tau = 0 gives (gain, 0)."""
    if lag_tau_s <= 0.0:
        return gain, 0.0
    k = factor * factor / lag_tau_s
    if k > LAG_GAIN_RAISE * gain:
        k = LAG_GAIN_RAISE * gain
    c = (2.0 * sqrt(lag_tau_s * k) - 1.0) / k
    return k, (c if c > 0.0 else 0.0)  # c < 0 would be no damping term at all


def lookahead_m(v_mps: float, lag_tau_s: float, dist_m: float) -> float:
    """How far ahead along the heading to predict the position: v tau, within
    +- LOOKAHEAD_MAX_FRACTION * dist_m (see above)."""
    d = v_mps * lag_tau_s
    lim = LOOKAHEAD_MAX_FRACTION * dist_m
    return lim if d > lim else (-lim if d < -lim else d)


class Settle:
    """Has the vehicle been at rest, in tolerance, for window_s?

    Over the last window_s of pose samples: the mean speed and turn rate (displacement / time)
    are below the thresholds and the mean position and heading errors within tolerance. Means
    over a window average the sensor noise out where a one-sample test would not."""

    __slots__ = ("window_s", "speed_max_mps", "rate_max_radps", "_buf")

    def __init__(self, window_s: float, speed_max_mps: float, rate_max_radps: float) -> None:
        self.window_s = window_s
        self.speed_max_mps = speed_max_mps
        self.rate_max_radps = rate_max_radps
        self._buf: deque[tuple[float, float, float, float, float, float]] = deque()

    def reset(self) -> None:
        self._buf.clear()

    def update(self, t_s: float, theta_rad: float, x_m: float, y_m: float, e_pos_m: float,
               e_yaw_rad: float, pos_tol_m: float, yaw_tol_rad: float) -> bool:
        """One pose sample (theta unwrapped) with its position and heading errors."""
        buf = self._buf
        if buf and t_s <= buf[-1][0]:
            buf.clear()  # time went back (restart): start the window again
        buf.append((t_s, theta_rad, x_m, y_m, e_pos_m, e_yaw_rad))
        # Keep the newest sample that is at least window_s old as the window's start.
        while len(buf) > 1 and t_s - buf[1][0] >= self.window_s:
            buf.popleft()
        t0, th0, x0, y0, _, _ = buf[0]
        span = t_s - t0
        if span < self.window_s or span <= 0.0:
            return False
        if hypot(x_m - x0, y_m - y0) > self.speed_max_mps * span:
            return False
        if abs(theta_rad - th0) > self.rate_max_radps * span:
            return False
        n = len(buf)
        e_pos = sum(b[4] for b in buf) / n
        e_yaw = sum(b[5] for b in buf) / n
        return e_pos <= pos_tol_m and abs(e_yaw) <= yaw_tol_rad
