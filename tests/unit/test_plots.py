"""Figures from a real offline run; the control-log and .tlog readers."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.paper import paper_plan, start_pose
from vfo_rt.cli import main, plots
from vfo_rt.core.controller import LIMIT_NAMES
from vfo_rt.core.simulation import TRACE_KEYS, simulate
from vfo_rt.core.vfo import ControllerConfig, Limits
from vfo_rt.io.tlog import TlogWriter

needs_mpl = pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None,
                               reason="matplotlib not installed")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run() -> tuple:
    plan = paper_plan("SimA")
    # A yaw-rate limit, so the shaded "limited" intervals are drawn too; 50 Hz keeps it quick.
    cfg = ControllerConfig(limits=Limits(omega_max_radps=2.0))
    res = simulate(plan, cfg, start_pose=start_pose(), rate_hz=50.0, record=True)
    assert res.complete
    return plan, res.trace


def _is_png(path: Path, min_bytes: int = 10_000) -> bool:
    return path.read_bytes()[:8] == PNG_MAGIC and path.stat().st_size > min_bytes


@needs_mpl
def test_plot_plan_and_run_write_pngs(run: tuple, tmp_path: Path) -> None:
    plan, trace = run
    plots.plot_plan(plan, tmp_path / "plan.png")
    plots.plot_run(plan, trace, tmp_path / "sub" / "run.png", limit_names=LIMIT_NAMES)
    assert _is_png(tmp_path / "plan.png")
    assert _is_png(tmp_path / "sub" / "run.png", 50_000)


def test_posture_errors_converge_and_jump_at_switches(run: tuple) -> None:
    plan, trace = run
    eth, ex, ey = plots.posture_errors(plan, trace)
    assert len(eth) == len(trace["t"])
    # Toward way-point 1 at the start: q_t1 - q0.
    th0, x0, y0 = start_pose()
    w1 = plan.waypoints[0]
    assert (ex[0], ey[0]) == pytest.approx((w1.x_m - x0, w1.y_m - y0))
    assert eth[0] == pytest.approx(math.remainder(plan.theta_rad[0] - th0, 2 * math.pi))
    assert abs(ex[-1]) < 0.01 and abs(ey[-1]) < 0.01 and abs(eth[-1]) < 0.01
    assert all(-math.pi <= e <= math.pi for e in eth)


def _write_jsonl(path: Path, trace: dict, n: int, torn_tail: bool = False) -> None:
    with open(path, "w") as f:
        for k in range(n):
            f.write(json.dumps({key: trace[key][k] for key in TRACE_KEYS}) + "\n")
        if torn_tail:
            f.write('{"t": 1.0, "theta": ')


def test_load_control_log_jsonl(run: tuple, tmp_path: Path) -> None:
    _plan, trace = run
    p = tmp_path / "control.jsonl"
    _write_jsonl(p, trace, 200, torn_tail=True)  # killed mid-write: the torn line is dropped
    got = plots.load_control_log(p)
    assert set(got) == set(TRACE_KEYS)
    assert len(got["t"]) == 200
    assert got["x"] == pytest.approx(trace["x"][:200])
    assert all(isinstance(s, int) for s in got["segment"])


def test_load_control_log_csv(run: tuple, tmp_path: Path) -> None:
    _plan, trace = run
    p = tmp_path / "control.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(plots.LOG_KEYS)
        for k in range(150):
            w.writerow([repr(trace[key][k]) for key in plots.LOG_KEYS])
    got = plots.load_control_log(p)
    assert list(got) == list(plots.LOG_KEYS)
    assert got["u1"] == pytest.approx(trace["u1"][:150])
    assert got["segment"] == trace["segment"][:150]


def test_load_control_log_names_a_bad_line(tmp_path: Path) -> None:
    p = tmp_path / "bad.jsonl"
    p.write_text('{"t": 0}\nnot json\n{"t": 1}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2"):
        plots.load_control_log(p)


def _tlog_of(trace: dict, path: Path, n: int, att_offset_ms: int = 0) -> None:
    """What a service's tlog holds: firmware poses, service setpoints, one way-point reached."""
    fw = mav.MAVLink(None, 1, 1)
    svc = mav.MAVLink(None, 1, 191)
    with TlogWriter(path) as w:
        for k in range(n):
            ms = 1000 + 20 * k
            wall = 1e9 + 0.001 * k
            th, x, y = trace["theta"][k], trace["x"][k], trace["y"][k]
            w.write_frame(mav.MAVLink_local_position_ned_message(ms, x, y, 0, 0, 0, 0).pack(fw), wall)
            att = mav.MAVLink_attitude_message(ms + att_offset_ms, 0, 0, th, 0, 0, 0)
            w.write_frame(att.pack(fw), wall)
            sp = mav.MAVLink_set_position_target_local_ned_message(
                ms, 1, 1, mav.MAV_FRAME_BODY_NED, 0, 0, 0, 0, trace["u2"][k], 0, 0, 0, 0, 0, 0,
                trace["u1"][k])
            w.write_frame(sp.pack(svc), wall + 1e-4)
            if k == n // 2:
                w.write_frame(mav.MAVLink_mission_item_reached_message(1).pack(fw), wall + 2e-4)


@pytest.mark.parametrize("att_offset_ms", [0, 7])  # 7: stamped apart, as ArduPilot does
def test_trace_from_tlog(run: tuple, tmp_path: Path, att_offset_ms: int) -> None:
    _plan, trace = run
    p = tmp_path / "run.tlog"
    _tlog_of(trace, p, 100, att_offset_ms)
    got = plots.trace_from_tlog(p)
    assert got["t"][:3] == pytest.approx([0.0, 0.02, 0.04])
    assert got["x"] == pytest.approx(trace["x"][:100], abs=1e-5)  # float32 on the wire
    assert got["theta"] == pytest.approx(trace["theta"][:100], abs=1e-5)
    assert got["u1"] == pytest.approx(trace["u1"][:100], abs=1e-4)
    assert got["segment"][:51] == [1] * 50 + [2] and got["segment"][-1] == 2


@needs_mpl
def test_cli_plot_from_control_log_with_mission(run: tuple, tmp_path: Path, capsys) -> None:
    _plan, trace = run
    log = tmp_path / "control.jsonl"
    _write_jsonl(log, trace, len(trace["t"]))
    out = tmp_path / "fig.png"
    assert main(["plot", str(log), "-o", str(out), "--mission", "simA"]) == 0
    assert _is_png(out, 50_000)
    assert "wrote" in capsys.readouterr().out


def test_missing_matplotlib_message(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real = builtins.__import__

    def no_mpl(name: str, *a, **kw):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_mpl)
    with pytest.raises(plots.PlotError, match=r"pip install vfo-rt\[plot\]"):
        plots._pyplot()
