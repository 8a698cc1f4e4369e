"""--cpus in the real processes: vfo-sim and vfo-rt run take the option (or refuse a bad one)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vfo_rt.io import affinity
from vfo_rt.testing import Harness, start_service, start_sim

needs_affinity = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                                    reason="no sched_setaffinity on this OS")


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
