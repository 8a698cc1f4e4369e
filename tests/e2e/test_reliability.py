"""Reliability scenarios (tools/reliability.py) at small sizes: real simulator and service
processes on loopback with injected faults. The report script runs them with more trials."""

from __future__ import annotations

import math
import random

import pytest

from tools import reliability as rel
from tools.reliability import ScenarioResult


def explain(res: ScenarioResult) -> str:
    return "\n".join([*res.problems, *(str(t.info) for t in res.trials)])


def all_succeed(res: ScenarioResult) -> None:
    assert res.corruptions == 0, explain(res)
    assert res.successes == len(res.trials) > 0, explain(res)


# ---- pure helpers ---------------------------------------------------------------------------
def test_random_missions_are_valid_and_compare_as_stored():
    from vfo_rt.mission.route import RouteSettings, build_route

    rng = random.Random(3)
    for n in (5, 12, 50):
        items = rel.random_mission(rng, n)
        assert len(items) == n and [it.seq for it in items] == list(range(n))
        build_route(items, RouteSettings())  # raises if the service would refuse it
        assert rel.same_mission(items, items)
        moved = [*items[:-1], rel.replace(items[-1], x=items[-1].x + 1e-3)]
        assert not rel.same_mission(items, moved)
    a = rel.sima()
    b = [rel.replace(it, param2=float(rel.np.float32(it.param2))) for it in a]
    assert rel.same_mission(a, b)  # equal as float32
    assert not rel.same_mission(a, a[:-1])
    nan_yaw = [*a[:-1], rel.replace(a[-1], param4=math.nan)]
    assert rel.same_mission(nan_yaw, nan_yaw)


def test_loop_stats_parsing():
    p = rel.parse_loop_stats
    assert p("Loop err p99 0.00ms tick p99 0.22ms ovr 0") == {"tick_p99_s": pytest.approx(2.2e-4)}
    line = "loop 50 Hz: err p50 0 ms p99 0 ms, tick p50 0.07 ms p99 2.91 ms max 7.17 ms"
    assert p(line) == {"tick_p99_s": pytest.approx(2.91e-3)}
    assert p("Mission complete") is None


def test_report_table_lists_every_scenario_row():
    rows = [
        ScenarioResult("a", [rel.Trial(rel.SUCCESS), rel.Trial(rel.CLEAN, ["x"])], 1.2, ["n"]),
        ScenarioResult("bb", [rel.Trial(rel.CORRUPT, ["y"])], 30.0),
    ]
    text = rel.format_table(rows)
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["scenario", "trials"]
    assert lines[2].split()[:6] == ["a", "2", "1", "1", "0", "1"]
    assert lines[3].split()[:5] == ["bb", "1", "0", "0", "1"]


# ---- 1: upload with 20 % loss each way ------------------------------------------------------
def test_upload_loss_never_corrupts():
    # a shorter client reply timeout than the protocol's 1.5 s only to keep the test quick
    res = rel.upload_loss(6, min_items=5, max_items=12, seed=2, client_timeout_s=0.5)
    assert len(res.trials) == 6
    assert res.corruptions == 0, explain(res)
    # A clean failure (or a lost final ACK) is allowed now and then; most get through.
    assert res.successes >= 4, explain(res)


# ---- 2: odometry drops and delay ------------------------------------------------------------
def test_odom_faults_every_waypoint_passed():
    all_succeed(rel.odom_faults(1, parallel=True))


# ---- 3: vehicle link cut --------------------------------------------------------------------
@pytest.fixture(scope="module")
def cut_result() -> ScenarioResult:
    return rel.vehicle_cut(1, speedup=10.0, resume_s=6.0, diagnose=False)


def test_vehicle_cut_stops_the_rover_and_says_why(cut_result):
    res = cut_result
    assert res.corruptions == 0, explain(res)  # it stopped within the guided timeout
    info = res.trials[0].info
    assert "moved_for_sim_s" in info, explain(res)
    problems = " ".join(res.problems)
    assert "Odometry lost" not in problems, explain(res)
    assert "no simulator pose" not in problems and "not moving" not in problems, explain(res)


def test_vehicle_cut_mission_resumes_by_itself(cut_result):
    all_succeed(cut_result)


# ---- 4: ground station lost -----------------------------------------------------------------
def test_gcs_lost_holds_only_when_enabled():
    all_succeed(rel.gcs_lost(1, parallel=True))


# ---- 5: SIGKILL and restart; interrupted state writes ---------------------------------------
def test_sigkill_restart_restores_mission_and_params_and_stays_put():
    all_succeed(rel.sigkill_restart(1, speedup=10.0))


def test_state_store_survives_interrupted_writes():
    res = rel.state_store(kills=10)
    all_succeed(res)
    assert len(res.trials) > 300  # every byte offset of the file, twice, plus the kills


# ---- 6: simulator restart -------------------------------------------------------------------
def test_sim_restart_service_carries_on():
    all_succeed(rel.sim_restart(1, speedup=10.0))


# ---- 7: two ground stations -----------------------------------------------------------------
def test_two_gcs_second_upload_denied_while_first_runs():
    all_succeed(rel.two_gcs(1))


# ---- 8: soak --------------------------------------------------------------------------------
def test_soak_lockstep_memory_and_timing_flat():
    res = rel.soak(20_000)
    all_succeed(res)
    info = res.trials[0].info
    assert info["rss_growth_mb"] < 5.0
    assert info["mission_runs"] >= 3
