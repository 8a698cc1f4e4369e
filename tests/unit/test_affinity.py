"""--cpus: the cpulist parser, the pinning call, and the real processes that take the option."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vfo_rt.cli.demo import DemoConfig, load_mission, pin_cpu, service_argv, sim_argv
from vfo_rt.io import affinity
from vfo_rt.testing import Harness, start_service, start_sim

needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                                    reason="no sched_setaffinity on this OS")


def test_cpu_lists_parse_like_taskset():
    assert affinity.parse_cpu_list("3") == {3}
    assert affinity.parse_cpu_list("0,2") == {0, 2}
    assert affinity.parse_cpu_list("0-3, 6") == {0, 1, 2, 3, 6}
    for bad in ("", "a", "3-1", "-1", "1,,2", "0-x"):
        with pytest.raises(ValueError, match="--cpus"):
            affinity.parse_cpu_list(bad)


def test_format_is_the_inverse():
    for cpus in ({0}, {0, 1, 2, 5}, {1, 3}, {4, 5, 6, 7}):
        text = affinity.format_cpus(cpus)
        assert affinity.parse_cpu_list(text) == cpus
    assert affinity.format_cpus({0, 1, 2, 5}) == "0-2,5"


@needs_affinity
def test_a_cpu_outside_the_allowed_set_is_refused_with_the_ones_that_exist():
    allowed = affinity.allowed_cpus()
    assert allowed
    n = os.cpu_count() or 1
    with pytest.raises(ValueError, match=f"has CPUs {affinity.format_cpus(set(range(n)))}"):
        affinity.pin_process(frozenset({n + 63}))
    assert affinity.allowed_cpus() == allowed  # unchanged


def _cpus_of(pid: int) -> str:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Cpus_allowed_list:"):
            return line.split(":", 1)[1].strip()
    raise AssertionError("no Cpus_allowed_list")


def _wait_for(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


@needs_affinity
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
def test_sim_and_service_processes_run_on_the_cpus_asked_for():
    cpu = str(max(affinity.allowed_cpus() or {0}))
    procs = Harness()
    try:
        sim, port = start_sim(procs, "--lockstep", f"--cpus={cpu}")
        svc, _gcs = start_service(procs, port, "--clock", "vehicle", "--no-state",
                                  f"--cpus={cpu}")
        assert _cpus_of(sim.pid) == cpu
        assert _wait_for(lambda: _cpus_of(svc.pid) == cpu), _cpus_of(svc.pid)
        # every thread, the service's helper threads included
        for task in Path(f"/proc/{svc.pid}/task").iterdir():
            status = (task / "status").read_text()
            assert f"Cpus_allowed_list:\t{cpu}" in status
        first = procs.wait_for(svc, r".*\n").group(0)  # its first line of output
        assert f"CPUs {cpu}" in first, first
    finally:
        procs.close()


@pytest.mark.parametrize("cmd", [["-m", "firmware_sim", "--quiet"],
                                 ["-m", "vfo_rt.cli", "run", "--no-state"]])
@pytest.mark.parametrize("cpus", ["zero", "4096"])
def test_a_bad_cpu_list_exits_with_a_reason(cmd, cpus):
    r = subprocess.run([sys.executable, *cmd, f"--cpus={cpus}"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode in (1, 2), r
    assert "--cpus" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_demo_pins_both_children_in_lockstep_only(tmp_path):
    m = load_mission("simA")
    lock = DemoConfig(lockstep=True, out_dir=tmp_path)
    cpu = affinity.lockstep_cpu()
    assert pin_cpu(lock) == cpu
    pin = [] if cpu is None else [f"--cpus={cpu}"]
    for argv in (sim_argv(lock, m), service_argv(lock, 5760, 14550)):
        assert [a for a in argv if a.startswith("--cpus")] == pin
    for cfg in (DemoConfig(lockstep=True, pin_lockstep=False, out_dir=tmp_path),
                DemoConfig(speedup=10.0, out_dir=tmp_path), DemoConfig(out_dir=tmp_path)):
        assert pin_cpu(cfg) is None
        for argv in (sim_argv(cfg, m), service_argv(cfg, 5760, 14550)):
            assert not any(a.startswith("--cpus") for a in argv)
