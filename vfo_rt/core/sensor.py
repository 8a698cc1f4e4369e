"""The odometry estimate the vehicle reports: true pose plus optional seeded noise, delay, drops.

One sample is taken per odometry period. Each sample draws its noise and its drop decision
from one numpy Generator in a fixed order, so a given seed gives the same samples every run.
A delayed sample keeps its own measurement time stamp (it is old data, honestly stamped).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Sample:
    t_ms: int  # sim time of the measurement
    theta: float  # yaw, rad, not wrapped
    x: float  # north, m
    y: float  # east, m
    speed: float  # forward speed, m/s (body x)
    yaw_rate: float  # rad/s


@dataclass(frozen=True, slots=True)
class SensorParams:
    noise_pos_m: float = 0.0  # Gaussian std on x and y
    noise_yaw_rad: float = 0.0  # Gaussian std on yaw
    delay_samples: int = 0
    drop_prob: float = 0.0
    seed: int | None = 0

    def __post_init__(self) -> None:
        if not (self.noise_pos_m >= 0.0 and self.noise_yaw_rad >= 0.0):
            raise ValueError("noise std must be >= 0")
        if self.delay_samples < 0:
            raise ValueError("delay must be >= 0 samples")
        if not 0.0 <= self.drop_prob <= 1.0:
            raise ValueError("drop probability must be in [0, 1]")


class OdometrySensor:
    def __init__(self, params: SensorParams | None = None) -> None:
        self.p = params or SensorParams()
        self._rng = np.random.default_rng(self.p.seed)
        self._line: deque[Sample] = deque()

    def sample(
        self, t_ms: int, theta: float, x: float, y: float, speed: float, yaw_rate: float
    ) -> Sample | None:
        """Measure now; return the sample due out now, or None (dropped, or delay line filling)."""
        p = self.p
        nx, ny, nth = self._rng.standard_normal(3)
        dropped = bool(self._rng.random() < p.drop_prob)
        self._line.append(
            Sample(
                t_ms,
                theta + float(nth) * p.noise_yaw_rad,
                x + float(nx) * p.noise_pos_m,
                y + float(ny) * p.noise_pos_m,
                speed,
                yaw_rate,
            )
        )
        if len(self._line) <= p.delay_samples:
            return None
        out = self._line.popleft()
        return None if dropped else out
