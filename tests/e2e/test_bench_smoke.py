"""The benchmark command runs and prints its table (tiny sizes: this checks code paths, not
timings; the figures themselves come from `python -m tools.bench`)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tools.bench import main, table
from tools.bench_common import Row, at_most

ROOT = Path(__file__).resolve().parents[2]


def test_table_marks_pass_and_miss() -> None:
    rows = [Row("fast thing", 1.0, "ms", 2.0, "naive", at_most(1.5, "<= 1.5")),
            Row("slow thing", 3.0, "ms", 2.0, "naive", at_most(1.5, "<= 1.5")),
            Row("info only", 5.0, "x")]
    text = table(rows)
    lines = text.splitlines()
    assert [c.strip() for c in lines[0].split(" | ")] == [
        "figure", "value", "baseline", "ratio", "target", "result"]
    assert "PASS" in lines[2] and "0.5" in lines[2]
    assert "MISS" in lines[3] and "1.5" in lines[3]
    assert lines[4].rstrip().endswith("-")


def test_in_process_benchmarks_print_the_table(capsys) -> None:
    assert main(["--tiny", "--only", "controller,planner,simulate"]) == 0
    out = capsys.readouterr().out
    assert "figure" in out and "result" in out
    for fig in ("controller.step", "planner.plan", "simulate()"):
        assert fig in out
    assert "MISS (" in out or "all figures with a target PASS" in out


def test_process_benchmark_as_json() -> None:
    # A real `vfo-rt run` process and the bare responder, through the command line.
    p = subprocess.run([sys.executable, "-m", "tools.bench", "--tiny", "--only", "mission",
                        "--json"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    figs = [r["figure"] for r in out["rows"]]
    assert any("mission upload" in f for f in figs)
    assert all(r["value"] > 0 for r in out["rows"])
    assert out["machine"]["nproc"]


def test_unknown_benchmark_is_refused(capsys) -> None:
    try:
        main(["--only", "nope"])
    except SystemExit as e:
        assert e.code == 2
    assert "unknown benchmark" in capsys.readouterr().err


def test_overruns_are_matched_with_stalls_by_time_overlap():
    from tools.bench_loop import coinciding

    T = 0.01
    overruns = [(10.0, 0.005), (20.0, 0.001)]  # covering [9.985, 10.0] and [19.989, 20.0]
    assert coinciding(overruns, [(9.99, 0.002)], T) == 1  # stall [9.988, 9.99] overlaps
    assert coinciding(overruns, [(9.98, 0.002)], T) == 0  # ended before the first began
    assert coinciding(overruns, [(10.01, 0.02), (20.0, 0.003)], T) == 2
    assert coinciding([], [(1.0, 1.0)], T) == 0


def test_repeated_loop_runs_take_medians_and_sum_overruns():
    from tools.bench_loop import LoopRun, median_run

    def run(p99, ovr, late):
        return LoopRun(100.0, 30.0, 3000, 0.0, p99, 10 * p99, 20 * p99, 0.1, 0.2, ovr, 0.04,
                       True, late=late, steal_s=0.01)

    m = median_run([run(0.3, 0, []), run(0.1, 2, [(1.0, 0.01), (2.0, 0.02)]), run(0.2, 1,
                                                                               [(3.0, 0.01)])])
    assert m.err_p99_s == 0.2 and m.err_p999_s == 2.0 and m.overruns == 3
    assert len(m.late) == 3 and abs(m.steal_s - 0.03) < 1e-12


def test_plan_beside_loop_flies_the_loop_with_predictions_beside_it() -> None:
    """tools.plan_beside_loop's run, one second: the loop ticks on its grid while a thread
    predicts, and the switch interval it set is the interpreter's again after."""
    from tools.plan_beside_loop import run
    from vfo_rt.service.loop import GIL_SWITCH_S

    before = sys.getswitchinterval()
    line = run(GIL_SWITCH_S, 1.0, 50.0)
    assert line.startswith(f"GIL switch {GIL_SWITCH_S * 1e3:g} ms: ")
    assert " of 50 ticks; " in line and " predictions of " in line
    assert sys.getswitchinterval() == before


def test_ab_runs_each_side_from_its_own_code() -> None:
    # tools.bench_ab: HEAD exported by git archive against this checkout, one pair of 1 s
    # runs of the real loop rig (Service + vfo-sim), both pure Python so nothing is built.
    if shutil.which("git") is None or subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", "HEAD"],
            capture_output=True, check=False).returncode != 0:
        pytest.skip("not a git checkout: tools.bench_ab exports commits with git archive")
    res = subprocess.run([sys.executable, "-m", "tools.bench_ab", "HEAD", "--pairs", "1",
                          "--seconds", "1", "--pure", "--target", "1000", "--json"],
                         cwd=ROOT, capture_output=True, text=True, timeout=180, check=False)
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    before, after = d["before"]["runs"], d["after"]["runs"]
    assert len(before) == len(after) == 1
    assert Path(after[0]["code"]) == ROOT
    assert Path(before[0]["code"]) != ROOT and "vfo-bench-ab-" in before[0]["code"]
    for run in before + after:
        assert run["controller"] == "python"
        assert run["ticks"] == 100
        assert 0.0 < run["cpu_share"] < 2.0  # both CPUs at most
    assert d["ratio"] == pytest.approx(after[0]["cpu_share"] / before[0]["cpu_share"])
    assert d["verdict"] == "PASS" and d["controller"] == "python"
