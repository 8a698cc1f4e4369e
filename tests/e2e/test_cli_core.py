import json
import subprocess
import sys

import pytest

from tests.paper import tables


def vfo(*args):
    return subprocess.run([sys.executable, "-m", "vfo_rt.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_plan_json_sima():
    r = vfo("plan", "simA", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    wps = out["waypoints"]
    assert [w["seq"] for w in wps] == [1, 2, 3, 4, 5]
    assert [round(w["theta_rad"], 2) for w in wps] == tables()["SimA"]["theta_t"][1:]
    assert [w["planned"] for w in wps] == [True] * 4 + [False]
    assert all(w["direction"] == "forward" and w["t_hat_s"] > 0 for w in wps)
    assert out["predicted_duration_s"] == pytest.approx(sum(w["t_hat_s"] for w in wps))


def test_simulate_json_simb_matches_table_4():
    r = vfo("simulate", "simB", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["profile"] == "paper"
    passed = {w["index"]: w["passed_s"] for w in out["waypoints"]}
    for i in (2, 3, 4):
        assert passed[i] == pytest.approx(tables()["SimB"]["segments"][str(i)]["tau"], abs=0.15)
    assert out["mission_time_s"] == pytest.approx(39.8, abs=0.3)
    assert abs(out["final_orientation_error_rad"]) < 1e-3


def test_simulate_table_output_and_decel_profile():
    r = vfo("simulate", "simA", "--profile", "decel")
    assert r.returncode == 0 and "profile decel" in r.stdout and "mission time" in r.stdout


def test_bad_file_names_the_line_and_exits_2(tmp_path):
    f = tmp_path / "bad.waypoints"
    f.write_text("QGC WPL 110\n0\t0\t1\t16\t0\t0\t0\t0\t0\t0\t0\t1\n1\t0\t1\t16\t0\t0\t0\n")
    r = vfo("plan", str(f))
    assert r.returncode == 2 and "bad.waypoints:3" in r.stderr


def test_coincident_waypoints_exit_2(tmp_path):
    f = tmp_path / "dup.waypoints"
    rows = ["QGC WPL 110", "0\t0\t1\t16\t0\t0\t0\t0\t0\t0\t0\t1",
            "1\t0\t1\t16\t0\t0\t0\t0\t1\t1\t0\t1", "2\t0\t1\t16\t0\t0\t0\t0\t1\t1\t0\t1"]
    f.write_text("\n".join(rows) + "\n")
    r = vfo("simulate", str(f))
    assert r.returncode == 2 and "item 2" in r.stderr and "coincides" in r.stderr


def test_missing_file_exit_2():
    r = vfo("plan", "/nonexistent/mission.waypoints")
    assert r.returncode == 2 and "no such file" in r.stderr


def test_plan_and_simulate_plots(tmp_path):
    pytest.importorskip("matplotlib")
    plan_png, run_png = tmp_path / "plan.png", tmp_path / "run.png"
    assert vfo("plan", "simB", "--plot", str(plan_png)).returncode == 0
    assert vfo("simulate", "simB", "--profile", "decel", "--plot", str(run_png)).returncode == 0
    for p in (plan_png, run_png):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
