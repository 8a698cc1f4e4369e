"""`vfo-rt evaluate` in-process (--jobs 1): grid parsing and validation, metrics, rows, CSV,
errors. The parallel engines are in tests/e2e/test_evaluate_engines.py."""

from __future__ import annotations

import csv
import json
import math

import pytest

from vfo_rt.cli import main
from vfo_rt.cli.cmd_evaluate import UsageError, grid_points, parse_grid
from vfo_rt.cli.eval_jobs import Run, execute, plant_defaults, run_seed, start_pose
from vfo_rt.core.evaluation import path_length_m, run_metrics
from vfo_rt.core.prediction import polyline_deviation
from vfo_rt.core.simulation import simulate
from vfo_rt.mavlink.mission_plan import prepare_mission
from vfo_rt.mavlink.params import PARAM_DEFS
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing.mission_set import local_mission

DEFAULTS = {d.name: d.default for d in PARAM_DEFS}
PLANT = plant_defaults()


# --- grid ------------------------------------------------------------------------------------

def test_grid_lists_ranges_and_int_parameters() -> None:
    g = parse_grid(["VFO_ETA=1,2.5", "vfo_rate_hz=20,50", "VFO_KP=4:6:3"])
    assert g == [("VFO_ETA", [1.0, 2.5]), ("VFO_RATE_HZ", [20, 50]), ("VFO_KP", [4.0, 5.0, 6.0])]
    assert all(isinstance(v, int) for v in g[1][1])
    points = grid_points(g, dict(DEFAULTS))
    assert len(points) == 2 * 2 * 3
    assert points[0] == (("VFO_ETA", 1.0), ("VFO_RATE_HZ", 20), ("VFO_KP", 4.0))
    assert points[1] == (("VFO_ETA", 1.0), ("VFO_RATE_HZ", 20), ("VFO_KP", 5.0))  # last fastest
    assert grid_points([], dict(DEFAULTS)) == [()]


@pytest.mark.parametrize(("spec", "words"), [
    ("VFO_ETTA=1", "unknown parameter VFO_ETTA (did you mean VFO_ETA"),
    ("VFO_ETA=1,200", "VFO_ETA=200: 200 outside [0.0001, 100]"),
    ("VFO_RATE_HZ=50.5", "must be an integer"),
    ("VFO_ETA", "expected PARAM=v1,v2"),
    ("VFO_ETA=1,x", "not a number: 'x'"),
    ("VFO_ETA=1,nan", "not a finite number"),
    ("VFO_ETA=1:2", "expected PARAM=v1,v2"),
    ("VFO_ETA=1:2:0", "N must be a whole number"),
    ("VFO_ETA=1,1", "repeated"),
])  # fmt: skip
def test_grid_refusals_name_the_problem(spec: str, words: str) -> None:
    with pytest.raises(UsageError) as exc:
        parse_grid([spec])
    assert words in str(exc.value)


def test_grid_twice_and_relations_are_refused() -> None:
    with pytest.raises(UsageError, match="VFO_ETA given twice"):
        parse_grid(["VFO_ETA=1", "VFO_ETA=2"])
    # eta < kp, checked per grid point as the service checks a set
    with pytest.raises(UsageError, match=r"grid point VFO_ETA=6.*must be < VFO_KP"):
        grid_points(parse_grid(["VFO_ETA=1,6"]), dict(DEFAULTS))
    assert len(grid_points(parse_grid(["VFO_ETA=1,6", "VFO_KP=7"]), dict(DEFAULTS))) == 2


# --- metrics ---------------------------------------------------------------------------------

def test_polyline_deviation_geometry() -> None:
    poly_x, poly_y = [0.0, 2.0, 2.0], [0.0, 0.0, 2.0]  # east along x, then up y
    xs = [0.0, 1.0, 1.0, 3.0, 2.5, -1.0]
    ys = [0.0, 0.5, -0.3, 1.0, 2.0, 0.0]
    d, i = polyline_deviation(xs, ys, poly_x, poly_y)
    # (3, 1): 1 from the second segment; (-1, 0): 1 from the start, beyond the first segment
    assert d == pytest.approx(1.0) and i == 3
    d, i = polyline_deviation([1.0], [0.7], poly_x, poly_y)
    assert (d, i) == (pytest.approx(0.7), 0)
    # a zero-length segment is its point, not a division by zero
    d, _ = polyline_deviation([3.0], [4.0], [0.0, 0.0], [0.0, 0.0])
    assert d == pytest.approx(5.0)
    assert path_length_m([0.0, 3.0, 3.0], [0.0, 4.0, 0.0]) == pytest.approx(9.0)


def test_run_metrics_agree_with_the_recorded_trace() -> None:
    items = read_mission_file(builtin_mission("simA"))
    start = start_pose(items)
    prep = prepare_mission(items, DEFAULTS, None, start)
    plan = prep.route.plan
    assert plan is not None
    lean = simulate(plan, prep.config, start_pose=start, rate_hz=prep.rate_hz, record_path=True)
    full = simulate(plan, prep.config, start_pose=start, rate_hz=prep.rate_hz, record=True)
    assert lean.path_x_m == full.trace["x"] and lean.path_y_m == full.trace["y"]
    assert simulate(plan, prep.config, start_pose=start, rate_hz=prep.rate_hz).path_x_m == []
    m = run_metrics(plan, (start[1], start[2]), lean)
    assert m.complete and m.all_within_eps
    assert m.duration_s == lean.mission_time_s and m.end_time_s == lean.end_time_s
    tr = full.trace
    steps = [math.hypot(tr["x"][k + 1] - tr["x"][k], tr["y"][k + 1] - tr["y"][k])
             for k in range(len(tr["x"]) - 1)]
    assert m.path_length_m == pytest.approx(sum(steps), rel=1e-12)
    assert m.polyline_length_m < m.path_length_m
    k = round(m.max_dev_t_s * prep.rate_hz)
    assert (tr["x"][k], tr["y"][k]) == m.max_dev_xy_m
    assert tr["segment"][k] == m.max_dev_segment  # the controller's own segment then
    assert m.max_abs_u1_radps == pytest.approx(DEFAULTS["VFO_WMAX"])  # the yaw-rate limit bites


def test_a_run_that_misses_its_waypoints_is_not_within_eps() -> None:
    items = local_mission([(0.0, 0.0), (3.0, 0.0), (3.0, 3.0)], 90.0)
    row = execute([Run(0, "m", (), 0)], {"m": items}, DEFAULTS, PLANT, t_max_s=2.0)[0]
    assert row["error"] == "" and not row["complete"] and not row["all_within_eps"]
    assert math.isnan(row["duration_s"])
    assert row["end_time_s"] == pytest.approx(2.0)


# --- rows ------------------------------------------------------------------------------------

def test_seeds_come_from_the_run_key() -> None:
    a = run_seed(0, "simA", (("VFO_ETA", 1.0),))
    assert a == run_seed(0, "simA", (("VFO_ETA", 1.0),))
    assert len({a, run_seed(1, "simA", (("VFO_ETA", 1.0),)),
                run_seed(0, "simB", (("VFO_ETA", 1.0),)),
                run_seed(0, "simA", (("VFO_ETA", 2.0),))}) == 4


def test_noisy_rows_do_not_depend_on_batching() -> None:
    # With sensor noise the seed matters: batches of 1 and one batch of all give equal rows.
    missions = {"a": read_mission_file(builtin_mission("simA")),
                "b": read_mission_file(builtin_mission("simB"))}
    noisy = {**PLANT, "noise_pos": 0.01, "odom_drop": 0.1}
    runs = [Run(i, m, (("VFO_ETA", eta),), run_seed(3, m, (("VFO_ETA", eta),)))
            for i, (m, eta) in enumerate([("a", 2.0), ("a", 3.0), ("b", 2.0), ("b", 3.0)])]
    one = execute(runs, missions, DEFAULTS, noisy, 120.0, workers=1, batch_size=4)
    many = execute(runs, missions, DEFAULTS, noisy, 120.0, workers=1, batch_size=1)
    assert json.dumps(one) == json.dumps(many)
    assert one[0]["max_dev_m"] != one[2]["max_dev_m"]


def test_a_refused_grid_point_is_a_row_with_the_reason(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    far = local_mission([(0.0, 0.0), (0.0, 40.0)], 0.0)
    rows = execute([Run(0, "far", (("VFO_MAX_DIST", 10.0),), 0)], {"far": far}, DEFAULTS, PLANT,
                   60.0)
    assert rows[0]["error"].startswith("Mission rejected: item 1:")
    assert rows[0]["complete"] is False and math.isnan(rows[0]["max_dev_m"])


# --- the command -----------------------------------------------------------------------------

def test_csv_has_one_row_per_run(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs.csv"
    argv = ["evaluate", "simA", "simB", "--grid", "VFO_ETA=2,3.5", "--jobs", "1",
            "--no-progress", "--csv", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "summary over 2 missions x 2 grid points = 4 runs" in text
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["mission"], float(r["VFO_ETA"])) for r in rows] == [
        ("simA", 2.0), ("simA", 3.5), ("simB", 2.0), ("simB", 3.5)]
    assert all(r["complete"] == "True" and r["error"] == "" for r in rows)
    assert int(rows[1]["seed"]) == run_seed(0, "simA", (("VFO_ETA", 3.5),))  # --seed 0
    # the exact numbers of a direct run (repr: nothing lost on the way to the file)
    items = read_mission_file(builtin_mission("simB"))
    direct = execute([Run(0, "simB", (("VFO_ETA", 3.5),), 0)], {"simB": items}, DEFAULTS,
                     PLANT, 600.0)[0]
    assert float(rows[3]["max_dev_m"]) == direct["max_dev_m"]
    assert float(rows[3]["path_length_m"]) == direct["path_length_m"]
    assert float(rows[3]["duration_s"]) == direct["duration_s"]
    # a smaller eta cuts the corner less: the path is shorter
    assert float(rows[0]["path_length_m"]) < float(rows[1]["path_length_m"])


def test_json_and_the_mission_set(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--mission-set", "1:7", "--jobs", "1", "--no-progress",
                 "--json", "--t-max", "300"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["mission"] for r in doc["runs"]] == ["simA", "simB", "random00", "square3m",
                                                   "zigzag"]
    assert doc["summary"][0]["runs"] == 5


def test_a_directory_of_missions(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "b.waypoints").write_text(builtin_mission("simB").read_text())
    (tmp_path / "a.waypoints").write_text(builtin_mission("simA").read_text())
    (tmp_path / "notes.txt").write_text("not a mission")
    assert main(["evaluate", str(tmp_path), "--jobs", "1", "--no-progress", "--json"]) == 0
    assert [r["mission"] for r in json.loads(capsys.readouterr().out)["runs"]] == ["a", "b"]


@pytest.mark.parametrize(("argv", "words"), [
    (["simA", "--grid", "VFO_NOPE=1"], "unknown parameter VFO_NOPE"),
    (["simA", "--grid", "WP_SPEED=0,1"], "WP_SPEED=0: 0 outside [0.01, 10]"),
    (["simA", "--grid", "VFO_ETA=6"], "must be < VFO_KP"),
    ([], "no missions"),
    (["no_such_mission"], "no such file and no built-in mission"),
    (["simA", "--jobs", "0"], "--jobs must be >= 1"),
    (["simA", "--csv", "/no/such/dir/x.csv"], "--csv /no/such/dir/x.csv: no such directory"),
])  # fmt: skip
def test_cli_errors_before_anything_runs(argv: list[str], words: str, tmp_path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.csv"
    assert main(["evaluate", "--no-progress", "--csv", str(out), *argv]) == 2
    err = capsys.readouterr()
    assert words in err.err and err.out == ""
    assert not out.exists()


def test_paper_values_drive_as_simulate_paper(capsys: pytest.CaptureFixture[str]) -> None:
    # `evaluate --paper` and `simulate` (the paper's setting for simA) are the same run.
    assert main(["simulate", "simA", "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert main(["evaluate", "simA", "--paper", "--jobs", "1", "--no-progress", "--json"]) == 0
    run = json.loads(capsys.readouterr().out)["runs"][0]
    assert run["duration_s"] == sim["mission_time_s"] == pytest.approx(39.44, abs=0.01)
    for key in ("end_time_s", "max_abs_u1_radps", "max_abs_u2_mps", "final_position_error_m",
                "final_orientation_error_rad"):
        assert run[key] == sim[key], key
