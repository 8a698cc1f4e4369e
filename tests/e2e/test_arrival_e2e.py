"""Issue 14 over MAVLink: the service and vfo-sim in lockstep on a rover with lag (and on a
noisy one), judged from the simulator's true trajectory (tools/arrival.py, a small subset)."""

from __future__ import annotations

import pytest

from tools.arrival import PLANTS, fly, missions, service_params

CASES = {c.name: c for c in PLANTS}
MISSIONS = {m.name: m for m in missions()}


@pytest.fixture(scope="module")
def ideal_times(tmp_path_factory):
    out = {}
    for name in ("simB", "zigzag150"):
        r = fly(MISSIONS[name], CASES["ideal"], tmp_path_factory.mktemp("ideal"), 120.0)
        assert not r.notes, r.notes
        out[name] = r.time_s
    return out


@pytest.mark.parametrize("plant", ["lag", "noisy", "sluggish"])
@pytest.mark.parametrize("mission", ["simB", "zigzag150"])
def test_arrives_and_stays_arrived(tmp_path, ideal_times, plant, mission):
    case = CASES[plant]
    r = fly(MISSIONS[mission], case, tmp_path, 120.0)
    assert not r.notes, r.notes
    # 2 s (vehicle time) after "Mission complete", from the true trajectory.
    assert r.pos_err_m <= case.eps_m, r
    assert r.yaw_err_rad <= case.yaw_tol_rad, r
    assert r.wp_ok, r  # every way-point within eps of the true path
    assert r.max_u1 <= service_params(case)["VFO_WMAX"] + 1e-6, r
    assert abs(r.predicted_s / r.time_s - 1.0) <= 0.02, r  # vfo-rt simulate's prediction
    assert r.time_s <= 1.10 * ideal_times[mission], (r.time_s, ideal_times[mission])


def test_two_lockstep_runs_give_identical_control_logs(tmp_path):
    runs = []
    for k in range(2):
        d = tmp_path / str(k)
        d.mkdir()
        # The simulator stops at the same vehicle time in both runs: the logs end together.
        runs.append(fly(MISSIONS["simA"], CASES["noisy"], d, 120.0,
                        sim_extra=("--duration", "28")))
    a, b = (r.log for r in runs)
    assert a and a.count("\n") > 1000
    assert a == b
