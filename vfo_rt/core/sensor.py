"""The odometry estimate the vehicle reports: true pose plus optional seeded noise, delay, drops.

One sample is taken per odometry period. Each sample draws its noise and its drop decision
from one numpy Generator in a fixed order, so a given seed gives the same samples every run.
A delayed sample keeps its own measurement time stamp (it is old data, honestly stamped).
"""

from __future__ import annotations

import math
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
        p = self.p
        # No noise and no drops: a sample's draws change nothing (v + n * 0.0 is v bit for bit
        # unless v is -0.0, and random() < 0 never holds), so they are skipped and owed, and
        # replayed in order before the generator is next needed: same samples, same stream.
        self._exact = p.noise_pos_m == 0.0 and p.noise_yaw_rad == 0.0 and p.drop_prob == 0.0
        self._owed = 0

    def sample(
        self, t_ms: int, theta: float, x: float, y: float, speed: float, yaw_rate: float
    ) -> Sample | None:
        """Measure now; return the sample due out now, or None (dropped, or delay line filling)."""
        p = self.p
        if self._exact and not (_neg_zero(theta) or _neg_zero(x) or _neg_zero(y)):
            self._owed += 1
            # + 0.0 as the draw's n * 0.0 would: an int pose becomes a float the same way
            self._line.append(Sample(t_ms, theta + 0.0, x + 0.0, y + 0.0, speed, yaw_rate))
            dropped = False
        else:
            self._replay()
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

    def _replay(self) -> None:
        """Draw what skipped samples would have drawn, in their order."""
        rng = self._rng
        for _ in range(self._owed):
            rng.standard_normal(3)
            rng.random()
        self._owed = 0


def _neg_zero(v: float) -> bool:
    return v == 0.0 and math.copysign(1.0, v) < 0.0
