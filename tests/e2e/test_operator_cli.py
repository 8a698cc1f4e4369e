"""Refusals and help that teach, through the commands themselves: `vfo-rt plan` and `vfo-sim`
help, path plots north-up for global missions, `vfo-rt plot` trimming a .tlog to the armed part,
and the demo's table for a user's own mission."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.tlog import TlogWriter

needs_mpl = pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None,
                               reason="matplotlib not installed")
LOITER = ("item 2: MAV_CMD_NAV_LOITER_TIME (19) not supported; supported: MAV_CMD_NAV_WAYPOINT "
          "(16), MAV_CMD_DO_CHANGE_SPEED (178), MAV_CMD_DO_SET_REVERSE (194)")

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vfo_rt.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout_s)


def _flat(text: str) -> str:
    return " ".join(text.split())


def _wpl(path: Path, rows: list[tuple[int, int, float, float, float]]) -> Path:
    """rows: (frame, command, param1, x, y) after a local home row at the origin."""
    lines = ["QGC WPL 110", "0\t1\t1\t16\t0\t0\t0\t0\t0\t0\t0\t1"]
    for seq, (frame, cmd, p1, x, y) in enumerate(rows, start=1):
        lines.append(f"{seq}\t0\t{frame}\t{cmd}\t{p1}\t0\t0\t0\t{x}\t{y}\t0\t1")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_plan_names_an_unsupported_command_and_the_supported_ones(tmp_path: Path) -> None:
    f = _wpl(tmp_path / "loiter.waypoints", [(1, 16, 0, 2, 0), (1, 19, 5, 0, 0), (1, 16, 0, 4, 1)])
    r = _cli("plan", str(f))
    assert r.returncode == 2
    assert r.stderr.strip() == f"vfo-rt: {f}: Mission rejected: {LOITER}"


def test_plan_help_tells_what_it_reads() -> None:
    text = _flat(_cli("plan", "--help").stdout)
    assert "local NED or global frames" in text and ".plan" in text
    assert "--max-dist MAX_DIST" in text and "VFO_MAX_DIST does (5000)" in text


def test_sim_help_shows_defaults() -> None:
    r = subprocess.run([sys.executable, "-m", "firmware_sim", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    text = _flat(r.stdout)
    assert "home = local origin (deg, deg, m) (default: -35.363261,149.16523,584)" in text
    assert "initial yaw (rad) and north, east (m) (default: 0,0,0)" in text
    assert "--odom-rate HZ default ODOMETRY rate; its period is rounded to whole ms (default: 50.0)" in text
    assert "--baud BAUD serial baud rate (default: 115200)" in text
    assert "(default: None)" not in text and "(default: False)" not in text


def _global_plan(path: Path) -> Path:
    lat0, lon0 = -35.363261, 149.165230
    pts = [(lat0 + 3e-5, lon0), (lat0 + 3e-5, lon0 + 4e-5), (lat0 + 6e-5, lon0 + 4e-5)]
    items = [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
              "doJumpId": k, "params": [0, 0, 0, None, la, lo, 0]}
             for k, (la, lo) in enumerate(pts, start=1)]
    path.write_text(json.dumps({"fileType": "Plan", "version": 1, "mission": {
        "items": items, "plannedHomePosition": [lat0, lon0, 0]}}))
    return path


def _axis_labels(svg: Path) -> tuple[str, str]:
    """(horizontal, vertical) axis labels of a matplotlib SVG (text is kept in comments)."""
    text = svg.read_text()
    x_part, y_part = text.split('id="matplotlib.axis_2"', 1)
    last = re.findall(r"<!-- (.*?) -->", x_part.split('id="matplotlib.axis_1"', 1)[1])[-1]
    first_y = [t for t in re.findall(r"<!-- (.*?) -->", y_part) if "[m]" in t][0]
    return last, first_y


@needs_mpl
def test_plan_plots_a_global_mission_north_up_and_the_paper_as_drawn(tmp_path: Path) -> None:
    svg = tmp_path / "global.svg"
    r = _cli("plan", str(_global_plan(tmp_path / "g.plan")), "--plot", str(svg))
    assert r.returncode == 0, r.stderr
    assert _axis_labels(svg) == ("east [m]", "north [m]")
    paper = tmp_path / "simA.svg"
    assert _cli("plan", "simA", "--plot", str(paper)).returncode == 0
    assert _axis_labels(paper) == ("x (north) [m]", "y (east) [m]")
    forced = tmp_path / "forced.svg"
    assert _cli("plan", "simA", "--plot", str(forced), "--axes", "north-up").returncode == 0
    assert _axis_labels(forced) == ("east [m]", "north [m]")


def _tlog(path: Path) -> None:
    """60 s of poses at 10 Hz, armed from 20 s to 35 s, as the service's .tlog holds them."""
    fw = mav.MAVLink(None, 1, 1)
    with TlogWriter(path) as w:
        for k in range(600):
            ms, wall = 100 * k, 1e9 + 0.1 * k
            if k % 10 == 0:
                armed = 200 <= k < 350
                flags = mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
                hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER,
                                                   mav.MAV_AUTOPILOT_ARDUPILOTMEGA, flags, 4, 4, 3)
                w.write_frame(hb.pack(fw), wall)
            x = 0.01 * max(0, min(k, 350) - 200)
            w.write_frame(mav.MAVLink_local_position_ned_message(ms, x, 0, 0, 0, 0, 0).pack(fw), wall)
            w.write_frame(mav.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0).pack(fw), wall)


@needs_mpl
def test_plot_trims_a_tlog_to_the_armed_part(tmp_path: Path) -> None:
    log = tmp_path / "run.tlog"
    _tlog(log)
    r = _cli("plot", str(log), "-o", str(tmp_path / "armed.png"))
    assert r.returncode == 0, r.stderr
    assert f"{log}: 150 samples over 14.90 s while armed" in r.stdout
    r = _cli("plot", str(log), "-o", str(tmp_path / "whole.png"), "--whole-log")
    assert r.returncode == 0, r.stderr
    assert f"{log}: 600 samples over 59.90 s\n" in r.stdout


@pytest.mark.skipif(importlib.util.find_spec("firmware_sim") is None, reason="no simulator")
def test_demo_table_has_no_paper_columns_for_a_users_mission(tmp_path: Path) -> None:
    f = _wpl(tmp_path / "mine.waypoints", [(1, 16, 0, 0.5, 0.0), (1, 16, 0, 1.0, 0.3)])
    r = _cli("demo", "--mission", str(f), "--lockstep", "--out", str(tmp_path / "out"),
             "--no-tlog", timeout_s=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    lines = r.stdout.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("wp "))
    assert lines[k - 1] == "mine: planned orientations and pass times"
    assert lines[k].split() == ["wp", "seq", "x_m", "y_m", "theta_t", "kind", "passed_s"]
    assert [len(ln.split()) for ln in lines[k + 1:k + 3]] == [7, 7]
    assert "paper" not in "\n".join(lines[k - 1:k + 4])
