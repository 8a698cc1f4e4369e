import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.paper import paper_plan, tables
from vfo_rt.core.planner import VfoInputError, Waypoint, atan2c, plan, segment_bound_s


@pytest.mark.parametrize("sim", ["SimA", "SimB"])
def test_planned_orientations_match_tables_1_and_2(sim):
    p = paper_plan(sim)
    expected = tables()[sim]["theta_t"]
    for i in tables()[sim]["planned_indices"]:
        assert round(p.theta_rad[i - 1], 2) == pytest.approx(expected[i], abs=1e-9), i
    assert p.theta_rad[-1] == tables()["final_theta"]


def test_simb_is_on_the_continuous_branch():
    p = paper_plan("SimB")
    assert round(p.theta_rad[0], 2) == -5.02 and round(p.theta_rad[1], 2) == -3.31


def test_segment_bound_is_eq_44_with_gamma_zero():
    p = paper_plan("SimA")
    # ||e_2|| = sqrt(5): T = ||e|| (kp+eta) / (U2 (kp-eta))
    assert p.t_hat_s[1] == pytest.approx(math.sqrt(5) * 8.5 / (0.4 * 1.5))
    assert p.predicted_duration_s == pytest.approx(sum(p.t_hat_s))
    # Table 3 gives 31.8 for segment 2 with gamma at the segment start; gamma = 0 is a bit lower
    assert p.t_hat_s[1] == pytest.approx(tables()["SimA"]["segments"]["2"]["T_hat"], abs=0.2)
    assert segment_bound_s(1.0, 1.0, 2.0, 1.0) == pytest.approx(3.0)


def test_unknown_start_gives_no_first_bound():
    p = plan([Waypoint(1, 0), Waypoint(2, 0)], 0.0, 5, 3.5)
    assert p.t_hat_s[0] is None and p.predicted_duration_s is None


def test_atan2c_picks_nearest_branch():
    assert atan2c(0.0, -1.0, -3.0) == pytest.approx(-math.pi)
    assert atan2c(1.0, 0.0, 7.0) == pytest.approx(math.pi / 2 + 2 * math.pi)


@pytest.mark.parametrize(
    "kwargs, item, rule",
    [
        (dict(kp=0.0), None, "kp must be > 0"),
        (dict(kp=-1.0), None, "kp must be > 0"),
        (dict(eta=5.0), None, "eta must be in (0, kp)"),
        (dict(eta=0.0), None, "eta must be in (0, kp)"),
        (dict(eta=math.nan), None, "eta must be in (0, kp)"),
        (dict(wps=[]), None, "N must be >= 1"),
        (dict(wps=[Waypoint(0, 0), Waypoint(0, 0)]), 2, "coincides with the previous way-point"),
        (dict(wps=[Waypoint(0, math.nan)]), 1, "position must be finite"),
        (dict(wps=[Waypoint(0, math.inf)]), 1, "position must be finite"),
        (dict(wps=[Waypoint(1, 0), Waypoint(2, 0, eps_m=0.0)]), 2, "epsilon must be > 0"),
        (dict(wps=[Waypoint(1, 0, u2_mps=-1.0)]), 1, "U2 must be > 0"),
        (dict(wps=[Waypoint(1, 0, sgn=0)]), 1, "sgnU2 must be +1 or -1"),
        (dict(theta=math.nan), 1, "final orientation must be finite"),
    ],
)
def test_bad_input_is_refused_naming_item_and_rule(kwargs, item, rule):
    args = dict(wps=[Waypoint(1, 0)], theta=0.0, kp=5.0, eta=3.5)
    args.update(kwargs)
    with pytest.raises(VfoInputError) as ei:
        plan(args["wps"], args["theta"], args["kp"], args["eta"])
    assert ei.value.item == item and ei.value.rule == rule
    assert rule in str(ei.value)


def test_k1_is_checked_by_the_controller_config():
    from vfo_rt.core.vfo import ControllerConfig

    with pytest.raises(VfoInputError, match="k1 must be > 0"):
        ControllerConfig(k1=0.0)


coords = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    pts=st.lists(st.tuples(coords, coords), min_size=2, max_size=30, unique=True),
    sgns=st.lists(st.sampled_from([1, -1]), min_size=30, max_size=30),
    theta_n=st.floats(-10, 10),
)
def test_planner_branch_continuity(pts, sgns, theta_n):
    wps = [Waypoint(x, y, s) for (x, y), s in zip(pts, sgns)]
    if any(a.x_m == b.x_m and a.y_m == b.y_m for a, b in zip(wps, wps[1:])):
        return
    p = plan(wps, theta_n, 5.0, 3.5)
    th = p.theta_rad
    assert all(math.isfinite(t) for t in th)
    for a, b in zip(th, th[1:]):
        assert abs(a - b) <= math.pi + 1e-9  # nearest branch to the neighbour
