"""`vfo-rt evaluate` on real worker processes: --jobs 2 and the Dask engine (a LocalCluster of
2 worker processes on loopback) give exactly the rows of --jobs 1; Ray when it is installed."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import pytest

from vfo_rt.cli.eval_jobs import Run, execute, plant_defaults, run_seed
from vfo_rt.mavlink.params import PARAM_DEFS
from vfo_rt.testing.mission_set import mission_set

DEFAULTS = {d.name: d.default for d in PARAM_DEFS}
PLANT = plant_defaults(plant="diffdrive", noise_pos=0.005, noise_yaw=0.002, odom_delay=1,
                       odom_drop=0.05)


def _small_set() -> tuple[list[Run], dict[str, list]]:
    # a few short missions x 2 values, with noise: the seed must follow the run, not the worker
    ms = mission_set(2, 4)
    missions = {k: ms[k] for k in ("simA", "random00", "random01", "zigzag")}
    runs = []
    for name in missions:
        for eta in (2.0, 3.5):
            grid = (("VFO_ETA", eta),)
            runs.append(Run(len(runs), name, grid, run_seed(0, name, grid)))
    return runs, missions


def _exact(rows: list[dict]) -> str:
    return json.dumps(rows)  # every field, floats to the last bit (repr), NaN included


def test_jobs_2_gives_the_rows_of_jobs_1() -> None:
    runs, missions = _small_set()
    one = execute(runs, missions, DEFAULTS, PLANT, 300.0, workers=1)
    two = execute(runs, missions, DEFAULTS, PLANT, 300.0, workers=2, batch_size=1)
    assert len(one) == 8 and all(r["complete"] for r in one)
    assert _exact(two) == _exact(one)
    assert [r["mission"] for r in one[::2]] == list(missions)


def test_cli_jobs_2_csv_equals_jobs_1(tmp_path) -> None:
    outs = []
    for jobs in ("1", "2"):
        out = tmp_path / f"j{jobs}.csv"
        cmd = [sys.executable, "-m", "vfo_rt.cli", "evaluate", "simA", "simB", "--grid",
               "VFO_ETA=2,3.5", "--grid", "WP_SPEED=0.4,0.6", "--jobs", jobs, "--csv", str(out)]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        assert "8/8" in p.stderr  # the progress bar, on stderr
        outs.append(out.read_text())
    assert outs[0] == outs[1]
    assert len(outs[0].splitlines()) == 1 + 8


def test_dask_local_cluster_gives_the_rows_of_local() -> None:
    if importlib.util.find_spec("distributed") is None:
        pytest.skip("dask.distributed is not installed (pip install 'vfo-rt[dask]')")
    runs, missions = _small_set()
    local = execute(runs, missions, DEFAULTS, PLANT, 300.0, workers=1)
    dask = execute(runs, missions, DEFAULTS, PLANT, 300.0, engine="dask", workers=2,
                   batch_size=1)
    assert _exact(dask) == _exact(local)


def test_an_existing_dask_scheduler_through_the_cli(tmp_path) -> None:
    if importlib.util.find_spec("distributed") is None:
        pytest.skip("dask.distributed is not installed (pip install 'vfo-rt[dask]')")
    from dask.distributed import LocalCluster

    argv = ["simA", "simB", "--mission-set", "1:4", "--grid", "VFO_ETA=2,3.5",
            "--no-progress"]
    local = tmp_path / "local.csv"
    p = subprocess.run([sys.executable, "-m", "vfo_rt.cli", "evaluate", *argv, "--jobs", "1",
                        "--csv", str(local)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        out = tmp_path / "dask.csv"
        p = subprocess.run([sys.executable, "-m", "vfo_rt.cli", "evaluate", *argv, "--engine",
                            "dask", "--scheduler", cluster.scheduler_address, "--csv", str(out)],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
    assert out.read_text() == local.read_text()
    assert len(local.read_text().splitlines()) == 1 + 2 * 7  # 2 built-ins + the set of 5, x 2 etas


def test_ray_gives_the_rows_of_local() -> None:
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed (heavy: pip install 'vfo-rt[ray]' to test it)")
    runs, missions = _small_set()
    local = execute(runs, missions, DEFAULTS, PLANT, 300.0, workers=1)
    ray_rows = execute(runs, missions, DEFAULTS, PLANT, 300.0, engine="ray", workers=2,
                       batch_size=1)
    assert _exact(ray_rows) == _exact(local)


def test_a_missing_engine_is_a_clear_error() -> None:
    # Run in a child whose import of the engine fails, whatever is installed here.
    code = ("import sys; sys.modules['ray'] = None; sys.modules['dask'] = None; "
            "sys.modules['dask.distributed'] = None\n"
            "from vfo_rt.cli import main\n"
            "for e in ('dask', 'ray'):\n"
            "    print(main(['evaluate', 'simA', '--engine', e, '--no-progress']))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.stdout.split() == ["2", "2"], p.stderr
    assert "--engine dask needs dask.distributed: pip install 'vfo-rt[dask]'" in p.stderr
    assert "--engine ray needs ray: pip install 'vfo-rt[ray]'" in p.stderr


def test_the_throughput_benchmark_runs() -> None:
    # Tiny sizes: the code paths of tools/bench_evaluate.py, not its figures.
    p = subprocess.run([sys.executable, "-m", "tools.bench_evaluate", "--tiny", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    fig = json.loads(p.stdout)
    assert fig["rows_equal"] is True and fig["cli_runs"] == 24 and fig["runs_small"] == 8
    assert fig["jobs1_runs_per_s"] > 0 and fig["cli_wall_s"] > 0
