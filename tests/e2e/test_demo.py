"""`vfo-rt demo` end to end: real processes, real MAVLink, and nothing left running after it."""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("firmware_sim") is None,
                                reason="the simulator (firmware_sim) is not there yet")

PIDS = re.compile(r"vfo-sim pid (\d+) .*vfo-rt run pid (\d+)")


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # Still in the table: only acceptable as a zombie nobody has reaped yet.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] == "Z"
    except (OSError, IndexError):
        return True


def _procs_mentioning(text: str) -> list[int]:
    """Live processes whose command line contains `text` (the demo's out dir)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and not _gone(int(d.name)):
            found.append(int(d.name))
    return found


def _demo(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "vfo_rt.cli", "demo", "--out", str(out), *extra]


def test_demo_lockstep_sima(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    t0 = time.monotonic()
    r = subprocess.run(_demo(out, "--mission", "simA", "--lockstep"), capture_output=True,
                       text=True, timeout=120)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    text = r.stdout
    header = next(ln for ln in text.splitlines() if ln.lstrip().startswith("wp"))
    for col in ("theta_t", "paper", "passed_s", "paper_s"):
        assert col in header
    assert "Mission complete: tau_N" in text and "Reached waypoint #4" in text
    # Way-point 2 of SimA: planned 1.05 rad, passed at about the paper's 12.9 s.
    row2 = next(ln.split() for ln in text.splitlines() if ln.split()[:2] == ["2", "2"])
    assert float(row2[4]) == pytest.approx(1.05, abs=0.01)
    assert float(row2[7]) == pytest.approx(12.9, abs=0.3)
    m = re.search(r"mission time tau_N: ([\d.]+) s", text)
    assert m and float(m.group(1)) == pytest.approx(39.6, abs=0.5)
    for name in ("path.png", "errors.png", "inputs.png", "control.jsonl", "run.tlog"):
        assert (out / name).stat().st_size > 1000, name
    pids = PIDS.search(text)
    assert pids, text
    assert all(_gone(int(p)) for p in pids.groups())
    assert _procs_mentioning(str(out)) == []
    assert wall < 120


@pytest.mark.skipif(sys.platform != "linux", reason="uses /proc")
def test_demo_ctrl_c_stops_its_children(tmp_path: Path) -> None:
    out = tmp_path / "int"
    # Real time, so the run is still going when interrupted.
    # SIGINT back to its default in the child: under a shell's background job (`pytest &`) it is
    # inherited as ignored, and Python then installs no KeyboardInterrupt handler at all.
    p = subprocess.Popen(_demo(out, "--mission", "simB"), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines: list[str] = []
    pids = None
    try:
        deadline = time.monotonic() + 60
        assert p.stdout is not None
        while time.monotonic() < deadline:
            ln = p.stdout.readline()
            if not ln:
                break
            lines.append(ln)
            pids = pids or PIDS.search(ln)
            if "mode AUTO" in ln:
                break
        assert pids, "".join(lines)
        p.send_signal(signal.SIGINT)  # to the demo only: its own clean-up must end the others
        rest, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, "".join(lines) + rest
    assert all(_gone(int(x)) for x in pids.groups())
    assert _procs_mentioning(str(out)) == []
