"""The reliability report's pure helpers (tools/reliability/): random missions, the stored-
mission comparison, loop-statistics parsing and the table."""

from __future__ import annotations

import math
import random

import pytest

from tools import reliability as rel
from tools.reliability import ScenarioResult


def test_random_missions_are_valid_and_compare_as_stored():
    from vfo_rt.mission.route import RouteSettings, build_route

    rng = random.Random(3)
    for n in (5, 12, 50):
        items = rel.random_mission(rng, n)
        assert len(items) == n and [it.seq for it in items] == list(range(n))
        build_route(items, RouteSettings())  # raises if the service would refuse it
        assert rel.same_mission(items, items)
        moved = [*items[:-1], rel.replace(items[-1], x=items[-1].x + 1e-3)]
        assert not rel.same_mission(items, moved)
    a = rel.sima()
    b = [rel.replace(it, param2=float(rel.np.float32(it.param2))) for it in a]
    assert rel.same_mission(a, b)  # equal as float32
    assert not rel.same_mission(a, a[:-1])
    nan_yaw = [*a[:-1], rel.replace(a[-1], param4=math.nan)]
    assert rel.same_mission(nan_yaw, nan_yaw)


def test_loop_stats_parsing():
    p = rel.parse_loop_stats
    assert p("Loop err p99 0.00ms tick p99 0.22ms ovr 0") == {"tick_p99_s": pytest.approx(2.2e-4)}
    line = "loop 50 Hz: err p50 0 ms p99 0 ms, tick p50 0.07 ms p99 2.91 ms max 7.17 ms"
    assert p(line) == {"tick_p99_s": pytest.approx(2.91e-3)}
    assert p("Mission complete") is None


def test_report_table_lists_every_scenario_row():
    rows = [
        ScenarioResult("a", [rel.Trial(rel.SUCCESS), rel.Trial(rel.CLEAN, ["x"])], 1.2, ["n"]),
        ScenarioResult("bb", [rel.Trial(rel.CORRUPT, ["y"])], 30.0),
    ]
    text = rel.format_table(rows)
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["scenario", "trials"]
    assert lines[2].split()[:6] == ["a", "2", "1", "1", "0", "1"]
    assert lines[3].split()[:5] == ["bb", "1", "0", "0", "1"]
