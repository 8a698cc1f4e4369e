"""Reliability scenarios (tools/reliability/) at small sizes: real simulator and service
processes on loopback with injected faults. The report script runs them with more trials."""

from __future__ import annotations

import pytest

from tools import reliability as rel
from tools.reliability import ScenarioResult


def explain(res: ScenarioResult) -> str:
    return "\n".join([*res.problems, *(str(t.info) for t in res.trials)])


def all_succeed(res: ScenarioResult) -> None:
    assert res.corruptions == 0, explain(res)
    assert res.successes == len(res.trials) > 0, explain(res)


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
