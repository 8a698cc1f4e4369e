"""Issue 15 over MAVLink: with VFO_CORRIDOR on, the path the simulator really drove (its true
trajectory, lockstep with the service) stays inside the corridor and passes every way-point."""

from __future__ import annotations

from pathlib import Path

from tools.corridor_report import drive, driven_metrics, values
from vfo_rt.mavlink.mission_plan import prepare_mission
from vfo_rt.testing.mission_set import square_mission


def test_driven_square_stays_in_the_corridor(tmp_path: Path) -> None:
    items = square_mission()
    off = values("ideal", "off", 0.25)
    assert prepare_mission(items, off, None, None).prediction.max_dev_m > 0.5  # outside: 0.88 m
    vals = values("ideal", "corridor", 0.25)
    rows, t_s = drive(items, vals, "ideal", tmp_path, timeout_s=120.0)
    dev_m, all_within_eps = driven_metrics(rows, items)
    assert t_s == t_s  # the mission completed (not nan)
    assert all_within_eps
    assert dev_m <= 0.25
