"""OdometrySensor without noise or drops skips its random draws and replays them when needed:
the samples and the generator's stream must be exactly those of drawing every time."""

from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from vfo_rt.core.sensor import OdometrySensor, Sample, SensorParams


class DrawEveryTime:
    """The sensor as it was: every sample draws three normals and one uniform."""

    def __init__(self, p: SensorParams) -> None:
        self.p, self.rng, self.line = p, np.random.default_rng(p.seed), []

    def sample(self, t_ms, theta, x, y, speed, yaw_rate):
        p = self.p
        nx, ny, nth = self.rng.standard_normal(3)
        dropped = bool(self.rng.random() < p.drop_prob)
        self.line.append(Sample(t_ms, theta + float(nth) * p.noise_yaw_rad,
                                x + float(nx) * p.noise_pos_m, y + float(ny) * p.noise_pos_m,
                                speed, yaw_rate))
        if len(self.line) <= p.delay_samples:
            return None
        out = self.line.pop(0)
        return None if dropped else out


def _bits(s: Sample | None) -> tuple | None:
    if s is None:
        return None
    return (s.t_ms, *(type(v).__name__ + struct.pack("<d", v).hex()
                      for v in (s.theta, s.x, s.y, s.speed, s.yaw_rate)))


def _pose(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.15:
        return -0.0
    if r < 0.25:
        return 0.0
    if r < 0.3:
        return rng.choice((0, 3, math.inf))  # an int pose, and a broken plant's value
    return rng.uniform(-50, 50)


@pytest.mark.parametrize("params", [
    SensorParams(), SensorParams(seed=5), SensorParams(delay_samples=2),
    SensorParams(noise_pos_m=0.01, seed=3), SensorParams(noise_yaw_rad=0.02),
    SensorParams(drop_prob=0.3, seed=9), SensorParams(noise_pos_m=-0.0),
])
def test_same_samples_as_drawing_every_time(params: SensorParams) -> None:
    rng = random.Random(1)
    ref, fast = DrawEveryTime(params), OdometrySensor(params)
    for k in range(3000):
        args = (k * 20, _pose(rng), _pose(rng), _pose(rng), rng.random(), rng.random())
        assert _bits(fast.sample(*args)) == _bits(ref.sample(*args))
    fast._replay()
    assert fast._rng.bit_generator.state == ref.rng.bit_generator.state


def test_the_quiet_sensor_skips_its_draws() -> None:
    s = OdometrySensor()
    state = s._rng.bit_generator.state
    for k in range(10):
        s.sample(k * 20, 0.5, 1.0, 2.0, 0.1, 0.0)
    assert s._rng.bit_generator.state == state and s._owed == 10
