"""Issue 14's core maths: the lag-aware arrival speed, the settle test, the final stage that
regulates to the pose and holds it, no reversing in forward segments, one plant model."""

from __future__ import annotations

import math

import pytest

from vfo_rt.core.arrival import (
    LAG_GAIN_RAISE,
    LAG_POLE_FACTOR,
    LOOKAHEAD_MAX_FRACTION,
    Settle,
    arrival_speed,
    lag_gain,
    lag_pd_gains,
    lookahead_m,
)
from vfo_rt.core.planner import Waypoint, plan
from vfo_rt.core.plant import DiffDriveParams, DiffDrivePlant
from vfo_rt.core.sensor import OdometrySensor, SensorParams
from vfo_rt.core.simulation import simulate
from vfo_rt.core.unicycle import wrap_pi
from vfo_rt.core.vfo import ControllerConfig, Limits, VfoController
from vfo_rt.mavlink.params import PAPER_PARAMS, ParamStore, controller_config

SLUGGISH = DiffDriveParams(0.3, 0.05, 20.0, 0.2, 20.0)


def _plan(eps_m: float = 0.05, sgn: tuple[int, ...] = (1, 1, 1), yaw: float = 1.0):
    pts = [(1.5, 0.5), (2.5, 2.0), (1.0, 3.0)]
    return plan([Waypoint(x, y, s, eps_m, 0.4) for (x, y), s in zip(pts, sgn, strict=True)],
                yaw, kp=5.0, eta=3.5)


def _practical(**kw) -> ControllerConfig:
    return controller_config({**ParamStore().snapshot(), **kw})


def test_arrival_speed_stops_within_the_distance_with_the_lag():
    a, tau = 0.5, 0.2
    assert arrival_speed(0.4, a, 0.0, 0.01) == pytest.approx(math.sqrt(2 * a * 0.01))
    for d in (0.001, 0.02, 0.1):
        v = arrival_speed(10.0, a, tau, d)
        assert v * tau + v * v / (2 * a) == pytest.approx(d)  # lag distance + braking
        assert v < arrival_speed(10.0, a, 0.0, d)
    assert arrival_speed(0.4, a, tau, 100.0) == 0.4
    assert arrival_speed(0.4, a, tau, 0.0) == 0.0 and arrival_speed(0.4, a, tau, -1.0) == 0.0


def test_lag_gain_caps_only_for_a_lagging_plant():
    assert lag_gain(10.0, 0.0) == 10.0
    assert lag_gain(10.0, 0.2) == pytest.approx(5.0)
    assert lag_gain(1.0, 0.2) == 1.0


def test_lag_pd_gains_place_a_double_pole_capped_by_the_gain():
    assert lag_pd_gains(10.0, 0.0) == (10.0, 0.0)  # no lag: the plain gain
    assert lag_pd_gains(10.0, 0.2, 1.0) == pytest.approx((lag_gain(10.0, 0.2), 0.2))
    for gain, tau in ((10.0, 0.05), (10.0, 0.2), (100.0, 0.2), (5.0, 0.2), (10.0, 0.5)):
        k, c = lag_pd_gains(gain, tau)
        assert k == pytest.approx(min(LAG_GAIN_RAISE * gain, LAG_POLE_FACTOR**2 / tau))
        b = 1.0 + k * c  # tau s^2 + b s + k
        assert b * b - 4.0 * tau * k == pytest.approx(0.0, abs=1e-9)  # double root
    k, c = lag_pd_gains(100.0, 0.2)  # the cap does not bind: the pole is at -factor / tau
    assert -(1.0 + k * c) / 0.4 == pytest.approx(-LAG_POLE_FACTOR / 0.2)
    assert lag_pd_gains(10.0, 0.2, 0.1)[1] == 0.0  # never a negative c


def test_lookahead_is_v_tau_within_a_fraction_of_the_distance():
    assert lookahead_m(0.4, 0.2, 1.0) == pytest.approx(0.08)
    assert lookahead_m(-0.4, 0.2, 1.0) == pytest.approx(-0.08)
    assert lookahead_m(0.4, 0.2, 0.1) == pytest.approx(LOOKAHEAD_MAX_FRACTION * 0.1)
    assert lookahead_m(-0.4, 0.2, 0.1) == pytest.approx(-LOOKAHEAD_MAX_FRACTION * 0.1)
    assert lookahead_m(0.4, 0.0, 1.0) == 0.0


def _settle_time_s(factor: float, tau: float = 0.2, e0: float = 0.3, w0: float = 0.0) -> float:
    """The lagged yaw loop, from rest (w0) with error e0: time to stay within 5 mrad."""
    k, c = lag_pd_gains(10.0, tau, factor)
    e, w, dt, last_out = e0, w0, 1e-3, 0.0
    for n in range(5000):
        u = k * (e - c * w)
        w += (u - w) * dt / tau
        e -= w * dt
        if abs(e) > 0.005:
            last_out = (n + 1) * dt
    return last_out


def test_the_placed_pole_settles_a_lagging_turn_faster_than_one_over_tau():
    assert _settle_time_s(LAG_POLE_FACTOR) < 0.7 * _settle_time_s(1.0)


def test_settle_needs_rest_in_tolerance_for_the_window():
    s = Settle(0.5, 0.02, 0.05)
    # Moving at 0.1 m/s in tolerance: never settled.
    assert not any(s.update(k * 0.02, 0.0, 0.1 * k * 0.02, 0.0, 0.001, 0.0, 0.005, 0.005)
                   for k in range(60))
    s.reset()
    # Still but turning at 0.2 rad/s: not settled.
    assert not any(s.update(k * 0.02, 0.2 * k * 0.02, 0.0, 0.0, 0.001, 0.0, 0.005, 0.005)
                   for k in range(60))
    s.reset()
    got = [s.update(k * 0.02, 0.0, 0.0, 0.0, 0.001, 0.001, 0.005, 0.005) for k in range(40)]
    assert not any(got[:25]) and all(got[25:])  # only once a full window has passed
    s.reset()
    # At rest, but the mean position error out of tolerance.
    assert not any(s.update(k * 0.02, 0.0, 0.0, 0.0, 0.006, 0.0, 0.005, 0.005)
                   for k in range(60))


def test_settle_averages_sensor_noise():
    import random

    rng = random.Random(1)
    s = Settle(0.5, 0.02, 0.05)
    hits = [s.update(k * 0.02, rng.gauss(0, 0.003), rng.gauss(0, 0.002), rng.gauss(0, 0.002),
                     0.002, rng.gauss(0, 0.003), 0.05, 0.005) for k in range(200)]
    assert sum(hits) > 100  # noise alone does not keep it from settling


def test_paper_final_stage_is_unchanged_by_default():
    cfg = ControllerConfig()
    assert cfg.settle_s == 0.0 and cfg.allow_reverse and cfg.limits == Limits()
    assert controller_config({**ParamStore().snapshot(), **PAPER_PARAMS}).settle_s == 0.0


@pytest.mark.parametrize("sgn", [(1, 1, 1), (1, -1, 1)])
def test_sluggish_rover_arrives_settles_and_stays(sgn):
    p = _plan(0.05, sgn)
    cfg = _practical(VFO_LAG_TAU=0.2)
    r = simulate(p, cfg, (0.0, 0.0, 0.0), rate_hz=50.0, t_max_s=120.0, record=True,
                 settle_s=2.0, plant=DiffDrivePlant(SLUGGISH))
    assert r.complete
    assert r.final_position_error_m <= 0.05 and abs(r.final_orientation_error_rad) <= 0.01
    tr = r.trace
    assert max(abs(u) for u in tr["u1"]) <= cfg.limits.omega_max_radps + 1e-12
    # Forward segments never command u2 < 0 before the final stage (3rd segment is forward).
    seg, u2, e = tr["segment"], tr["u2"], tr["e_norm"]
    for i in range(len(u2)):
        s = sgn[int(seg[i]) - 1]
        if seg[i] < 3 or e[i] > 0.05:
            assert s * u2[i] >= 0.0


def test_sluggish_rover_is_within_ten_percent_of_the_ideal_time():
    """The lookahead in tracking and the placed poles of the final stage: issue 14's 10 %
    (on this forward mission; with its middle segment reversed it is 12 %)."""
    p = _plan(0.05)
    ideal = simulate(p, _practical(VFO_LAG_TAU=0.0), (0.0, 0.0, 0.0), rate_hz=50.0,
                     t_max_s=120.0)
    wheels = {"VFO_TRACK_W": 0.3, "VFO_WHEEL_MAX": 1.0}
    slow = simulate(p, _practical(VFO_LAG_TAU=0.2, **wheels), (0.0, 0.0, 0.0), rate_hz=50.0,
                    t_max_s=120.0, plant=DiffDrivePlant(SLUGGISH))
    assert ideal.complete and slow.complete
    assert slow.end_time_s <= 1.10 * ideal.end_time_s, (slow.end_time_s, ideal.end_time_s)
    # Without the lag allowed for, the same rover is slower: the bound above is not a given.
    blind = simulate(p, _practical(VFO_LAG_TAU=0.0, **wheels), (0.0, 0.0, 0.0), rate_hz=50.0,
                     t_max_s=120.0, plant=DiffDrivePlant(SLUGGISH))
    assert not blind.complete or blind.end_time_s > slow.end_time_s


def test_without_the_settle_test_the_sluggish_rover_coasts_off():
    """The open-loop zero after a one-sample yaw test: what issue 14 measured."""
    p = _plan(0.05)
    cfg = _practical(VFO_LAG_TAU=0.2, VFO_SETTLE_T=0.0)
    plant = DiffDrivePlant(SLUGGISH)
    ctl = VfoController(p, cfg)
    t, k = 0.0, 0
    while not ctl.status.complete and k < 6000:
        t = k * 0.02
        u1, u2 = ctl.step(t, wrap_pi(plant.theta), plant.x, plant.y)
        plant.step(u1, u2, 0.02)
        k += 1
    assert ctl.status.complete
    for _ in range(100):  # zero command for 2 s, as the service did
        plant.step(0.0, 0.0, 0.02)
    yaw_err = abs(wrap_pi(p.theta_rad[-1] - plant.theta))
    pos_err = math.hypot(plant.x - 1.0, plant.y - 3.0)
    assert yaw_err > 0.01 or pos_err > 0.05


def test_final_stage_keeps_holding_after_completion():
    p = _plan(0.05)
    r = simulate(p, _practical(VFO_LAG_TAU=0.0), (0.0, 0.0, 0.0), rate_hz=50.0,
                 t_max_s=120.0)
    assert r.complete
    ctl = VfoController(p, _practical(VFO_LAG_TAU=0.0))
    plant_pose = (0.0, 0.0, 0.0)
    th, x, y = plant_pose
    from vfo_rt.core.unicycle import step_exact

    k = 0
    while not ctl.status.complete:
        u1, u2 = ctl.step(k * 0.02, wrap_pi(th), x, y)
        th, x, y = step_exact(th, x, y, u1, u2, 0.02)
        k += 1
    # Pushed 3 cm along its heading and turned: it drives back and turns back.
    u1, u2 = ctl.step(k * 0.02, wrap_pi(th + 0.05), x + 0.03 * math.cos(th),
                      y + 0.03 * math.sin(th))
    assert u2 < 0.0 and u1 < 0.0 and ctl.status.complete


def test_simulate_with_a_sensor_is_repeatable():
    p = _plan(0.05)
    cfg = _practical()
    runs = [simulate(p, cfg, (0.0, 0.0, 0.0), rate_hz=50.0, t_max_s=120.0,
                     plant=DiffDrivePlant(DiffDriveParams(0.3, 0.05, 20.0, 0.05, 100.0)),
                     sensor=OdometrySensor(SensorParams(0.002, 0.003, 1, 0.05, 3)))
            for _ in range(2)]
    assert runs[0].complete and runs[0].end_time_s == runs[1].end_time_s
    assert runs[0].final_pose == runs[1].final_pose
