"""One controller per rover: a second `vfo-rt run` on the same state directory refuses to start,
naming the first; the lock goes with the first process."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from vfo_rt.testing import Harness, free_port, start_sim

ROOT = Path(__file__).resolve().parents[2]


def _run_argv(sim_port: int, state_dir: Path) -> list[str]:
    return ["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{sim_port}",
            "--gcs", f"udpin:127.0.0.1:{free_port()}", "--state-dir", str(state_dir)]


def _wait_holder(lock: Path, pid: int, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if lock.is_file() and lock.read_text().split("\n", 1)[0] == str(pid):
            return
        time.sleep(0.05)
    raise AssertionError(f"vfo-rt run (PID {pid}) did not take {lock}")


def test_second_run_on_the_same_state_dir_refuses(tmp_path: Path) -> None:
    state = tmp_path / "state"
    procs = Harness()
    try:
        _sim, port = start_sim(procs)
        first = procs.start(_run_argv(port, state))
        _wait_holder(state / "lock", first.pid)

        t0 = time.monotonic()
        second = subprocess.run([sys.executable, *_run_argv(port, state)], cwd=ROOT,
                                capture_output=True, text=True, timeout=30)
        took_s = time.monotonic() - t0
        assert second.returncode == 3, second.stderr
        assert took_s < 2.0
        err = second.stderr
        assert f"state directory {state} is in use by PID {first.pid}: " in err, err
        assert "vfo_rt.cli run --vehicle" in err  # the other one's command line
        assert "one controller per rover" in err
        assert first.poll() is None  # the first one carries on

        first.terminate()
        assert first.wait(timeout=10) == 0
        # Released at exit: a new run takes the directory.
        third = procs.start(_run_argv(port, state))
        _wait_holder(state / "lock", third.pid)
        assert third.poll() is None
    finally:
        procs.close()


def test_no_state_says_it_takes_no_lock() -> None:
    r = subprocess.run([sys.executable, "-m", "vfo_rt.cli", "run", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    assert "--no-state persist nothing; this also takes no state-directory lock" in text
