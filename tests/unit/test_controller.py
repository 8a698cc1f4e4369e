import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.paper import paper_plan, start_pose, tables
from vfo_rt.core.controller import LIMIT_NONE
from vfo_rt.core.planner import Waypoint, plan
from vfo_rt.core.simulation import simulate
from vfo_rt.core.unicycle import step_exact, wrap_pi
from vfo_rt.core.vfo import ControllerConfig, Limits, VfoController


def run(sim, **cfg):
    rate = cfg.pop("rate_hz", 100.0)
    return simulate(paper_plan(sim), ControllerConfig(**cfg), start_pose(), rate_hz=rate,
                    record=True)


@pytest.mark.parametrize("sim", ["SimA", "SimB"])
def test_paper_profile_reproduces_tables_3_and_4(sim):
    r = run(sim, profile="paper")
    ref = tables()[sim]
    times = {i: t for i, _seq, t in r.passed}
    assert sorted(times) == [1, 2, 3, 4, 5]
    for i in (2, 3, 4):
        assert times[i] == pytest.approx(ref["segments"][str(i)]["tau"], abs=0.15), i
    assert r.mission_time_s == pytest.approx(ref["tau_N"], abs=0.3)
    assert r.final_position_error_m <= tables()["parameters"]["epsilon"]
    assert abs(r.final_orientation_error_rad) <= 1e-3
    # no full turn at the end: the final stage turns the unwrapped heading by far less than pi
    k_n = int(round(r.mission_time_s * 100))
    assert abs(r.trace["theta"][-1] - r.trace["theta"][k_n]) < 0.1


@pytest.mark.parametrize("sim", ["SimA", "SimB"])
def test_every_waypoint_passed_within_eps(sim):
    r = run(sim, profile="paper")
    p = paper_plan(sim)
    x, y, seg = (np.array(r.trace[k]) for k in ("x", "y", "segment"))
    for i, _seq, t in r.passed:
        k = int(round(t * 100))
        w = p.waypoints[i - 1]
        assert math.hypot(x[k] - w.x_m, y[k] - w.y_m) <= w.eps_m + 1e-12
    assert list(np.unique(seg)) == [1, 2, 3, 4, 5]


def test_practical_profile_same_path_faster():
    paper, decel = run("SimA", profile="paper"), run("SimA", profile="decel")
    assert [p[:2] for p in decel.passed] == [p[:2] for p in paper.passed]
    for a, b in zip(paper.passed[:4], decel.passed[:4]):
        assert a[2] == b[2]  # identical until the last segment
    assert decel.complete and decel.end_time_s < 25.0
    assert decel.final_position_error_m <= 0.005
    assert paper.mission_time_s > 35.0


@pytest.mark.parametrize("sim", ["SimA", "SimB"])
def test_saturation_keeps_the_path(sim):
    free = run(sim, profile="paper")
    lim = run(sim, profile="paper", limits=Limits(omega_max_radps=2.0))
    assert free.max_abs_u1_radps > 2.0  # the limit is really active
    assert lim.max_abs_u1_radps <= 2.0 + 1e-12
    path = np.column_stack([free.trace["x"], free.trace["y"]])
    for x, y in zip(lim.trace["x"][::5], lim.trace["y"][::5]):
        assert np.min(np.hypot(path[:, 0] - x, path[:, 1] - y)) < 0.02
    assert [p[0] for p in lim.passed] == [1, 2, 3, 4, 5]
    assert lim.final_position_error_m <= 0.005


def test_all_limits_hold_at_every_step():
    lim = Limits(omega_max_radps=1.5, v_max_mps=0.3, track_width_m=0.4, wheel_speed_max_mps=0.35)
    r = run("SimB", profile="decel", limits=lim)
    u1, u2 = np.array(r.trace["u1"]), np.array(r.trace["u2"])
    assert np.all(np.abs(u1) <= 1.5 + 1e-12)
    assert np.all(np.abs(u2) <= 0.3 + 1e-12)
    assert np.all(np.abs(u2) + 0.2 * np.abs(u1) <= 0.35 + 1e-12)
    assert r.complete and [p[0] for p in r.passed] == [1, 2, 3, 4, 5]


def test_limit_scaling_keeps_curvature():
    p = paper_plan("SimA")
    c = VfoController(p, ControllerConfig(limits=Limits(omega_max_radps=0.5)))
    free = VfoController(p, ControllerConfig())
    pose = (2.5, -3.0, 3.2)
    a1, a2 = c.step(0.0, *pose)
    b1, b2 = free.step(0.0, *pose)
    assert abs(b1) > 0.5 and abs(a1) == pytest.approx(0.5)
    assert a1 / a2 == pytest.approx(b1 / b2)
    assert c.status.limit != LIMIT_NONE


def test_wrapped_yaw_gives_the_same_commands_as_unwrapped():
    """The controller sees yaw wrapped to (-pi, pi]; its output equals the continuous law's."""
    p = paper_plan("SimB")
    a, b = VfoController(p), VfoController(p)
    th, x, y = start_pose()
    th += 6 * math.pi  # a heading many turns away, as an unwrapped integrator would report
    for k in range(3000):
        u = a.step(k * 0.01, wrap_pi(th), x, y)
        v = b.step(k * 0.01, th, x, y)
        assert u == pytest.approx(v, abs=1e-9)
        th, x, y = step_exact(th, x, y, *u, 0.01)


def test_no_turn_in_place_at_the_end_when_final_yaw_is_a_turn_away():
    # final yaw given as -pi + 0.01 while the vehicle arrives heading about +pi - ...: the error
    # is taken on the nearest branch, so the final stage turns a little, not a full circle.
    p = plan([Waypoint(1.0, 0.0, eps_m=0.01), Waypoint(1.0, -1.0, eps_m=0.01)],
             -math.pi / 2 + 2 * math.pi, 5.0, 3.5, start_xy=(0.0, 0.0))
    r = simulate(p, ControllerConfig(profile="decel"), (0.0, 0.0, 0.0), record=True)
    assert r.complete
    th = np.array(r.trace["theta"])
    k_final = int(round(r.mission_time_s * 100))
    assert abs(th[-1] - th[k_final]) < 0.5


def test_bad_pose_stops_and_never_outputs_nan():
    c = VfoController(paper_plan("SimA"))
    assert c.step(0.0, math.nan, 0.0, 0.0) == (0.0, 0.0)
    assert c.step(0.0, 0.0, math.inf, 0.0) == (0.0, 0.0)


def test_pose_on_the_waypoint_is_finite():
    p = paper_plan("SimA")
    c = VfoController(p)
    w = p.waypoints[0]
    for pose in [(0.0, w.x_m, w.y_m), (1.0, w.x_m + 1e-12, w.y_m), (0.0, 1e9, -1e9)]:
        u1, u2 = c.step(0.0, *pose)
        assert math.isfinite(u1) and math.isfinite(u2)


def test_pass_through_between_samples_counts():
    """At a low rate the vehicle may cross a small eps-disc between samples; that is a pass."""
    p = plan([Waypoint(1.0, 0.0, eps_m=0.002), Waypoint(2.0, 0.0, eps_m=0.002)], 0.0, 5.0, 3.5)
    r = simulate(p, ControllerConfig(profile="decel"), (0.0, 0.0, 0.0), rate_hz=10.0)
    assert [q[0] for q in r.passed] == [1, 2] and r.complete


mission_pts = st.lists(
    st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=1, max_size=5, unique=True
)


@settings(max_examples=25, deadline=None)
@given(pts=mission_pts, sgns=st.lists(st.sampled_from([1, -1]), min_size=5, max_size=5),
       theta_n=st.floats(-math.pi, math.pi), start_th=st.floats(-math.pi, math.pi))
def test_random_missions_complete_without_spin(pts, sgns, theta_n, start_th):
    wps, prev = [], (0.0, 0.0)
    for (x, y), s in zip(pts, sgns):
        if math.hypot(x - prev[0], y - prev[1]) < 0.3:
            continue
        wps.append(Waypoint(x, y, s, eps_m=0.02, u2_mps=0.5))
        prev = (x, y)
    if not wps:
        return
    p = plan(wps, theta_n, 5.0, 3.5, start_xy=(0.0, 0.0))
    r = simulate(p, ControllerConfig(profile="decel"), (start_th, 0.0, 0.0), t_max_s=300,
                 record=True)
    assert [q[0] for q in r.passed] == list(range(1, len(wps) + 1))
    assert r.complete
    for key in ("u1", "u2", "theta_a"):
        assert np.all(np.isfinite(r.trace[key]))
    th = np.array(r.trace["theta"])
    k_final = int(round(r.mission_time_s * 100))
    assert abs(th[-1] - th[k_final]) <= math.pi + 1e-3  # no full turn in the final stage


def test_resync_after_a_gap_takes_the_nearest_branch():
    """Odometry returns after an unseen turn: across the gap the yaw is taken on the branch
    nearest theta_a, not unwrapped from the stale sample."""
    p = paper_plan("SimA")
    th, x, y = start_pose()
    results = {}
    for resync in (False, True):
        c = VfoController(p)
        for k in range(200):
            u = c.step(k * 0.01, wrap_pi(th), x, y)
            th, x, y = step_exact(th, x, y, *u, 0.01)
        tha = c.status.theta_a_rad
        c._th = tha + 2.0  # the last sample before the gap lagged theta_a by 2 rad
        c._th_meas = wrap_pi(c._th)
        if resync:
            c.resync()
        c.step(2.0, wrap_pi(tha - 2.5), x, y)  # turned -4.5 rad, unseen
        results[resync] = c.status.theta_a_rad - c._th
    assert abs(results[True] - 2.5) < 0.5  # the nearest branch: 2.5 rad to go
    assert abs(results[False]) > math.pi  # plain unwrapping would turn the long way
