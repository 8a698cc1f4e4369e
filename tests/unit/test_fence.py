"""Fence geometry (vfo_rt.mission.fence): building zones from items, refusals with the item
named, the ArduPilot semantics (inside every inclusion, outside every exclusion), paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.mission.fence import (
    CMD_CIRCLE_EXC,
    CMD_CIRCLE_INC,
    CMD_POLY_EXC,
    CMD_POLY_INC,
    CMD_RETURN,
    Fence,
    FenceError,
    build_fence,
)
from vfo_rt.mission.items import MissionItem

LOCAL = mav.MAV_FRAME_LOCAL_NED
GLOBAL = mav.MAV_FRAME_GLOBAL
HOME = (-35.363261, 149.165230)
SQUARE = [(0.0, 0.0), (0.0, 4.0), (4.0, 4.0), (4.0, 0.0)]


def poly(cmd: int, pts, seq0: int = 0, frame: int = LOCAL, count: float | None = None):
    n = len(pts) if count is None else count
    return [MissionItem(seq=seq0 + i, frame=frame, command=cmd, param1=n, x=x, y=y)
            for i, (x, y) in enumerate(pts)]


def circle(cmd: int, x: float, y: float, r: float, seq: int = 0, frame: int = LOCAL):
    return MissionItem(seq=seq, frame=frame, command=cmd, param1=r, x=x, y=y)


def renumber(items):
    return [it.with_seq(i) for i, it in enumerate(items)]


def refusal(items, origin=None) -> FenceError:
    with pytest.raises(FenceError) as info:
        build_fence(renumber(items), origin)
    return info.value


def test_inside_all_inclusions_and_outside_all_exclusions():
    # ArduPilot's default: the intersection of the inclusion zones.
    f = build_fence(renumber(poly(CMD_POLY_INC, SQUARE) + [circle(CMD_CIRCLE_INC, 4, 4, 2.5)]
                             + [circle(CMD_CIRCLE_EXC, 3.5, 3.5, 0.3)]))
    assert [z.name for z in f.zones] == ["inclusion polygon 1", "inclusion circle 1",
                                         "exclusion circle 1"]
    assert f.point_breach(3.0, 3.0) is None  # in both inclusions, out of the exclusion
    assert f.point_breach(1.0, 1.0) == "outside inclusion circle 1"  # in the square only
    assert f.point_breach(5.0, 5.0) == "outside inclusion polygon 1"  # in the circle only
    assert f.point_breach(3.5, 3.6) == "inside exclusion circle 1"
    assert f.point_breach(4.0, 2.5) is None  # on the square's edge: inside


def test_exclusion_polygon_and_numbering_per_kind():
    items = (poly(CMD_POLY_INC, [(-10, -10), (-10, 10), (10, 10), (10, -10)])
             + poly(CMD_POLY_EXC, SQUARE) + poly(CMD_POLY_EXC, [(5, 5), (5, 6), (6, 5)]))
    f = build_fence(renumber(items))
    assert [z.name for z in f.zones] == ["inclusion polygon 1", "exclusion polygon 1",
                                         "exclusion polygon 2"]
    assert [z.first_seq for z in f.zones] == [0, 4, 8]
    assert f.point_breach(2, 2) == "inside exclusion polygon 1"
    assert f.point_breach(5.2, 5.2) == "inside exclusion polygon 2"
    assert f.point_breach(5.8, 5.8) is None  # beyond the triangle's hypotenuse
    assert f.point_breach(0, 11) == "outside inclusion polygon 1"


def test_concave_polygon():
    u = [(0, 0), (0, 3), (3, 3), (3, 2), (1, 2), (1, 1), (3, 1), (3, 0)]  # a C opening east
    f = build_fence(poly(CMD_POLY_INC, u))
    assert f.point_breach(0.5, 1.5) is None
    assert f.point_breach(2.0, 1.5) == "outside inclusion polygon 1"  # in the notch
    assert f.point_breach(2.0, 0.5) is None


def test_global_items_about_the_origin():
    pts = [ned_to_latlon(x, y, *HOME) for x, y in SQUARE]
    f = build_fence(poly(CMD_POLY_INC, pts, frame=GLOBAL), HOME)
    assert f.point_breach(2.0, 2.0) is None and f.point_breach(4.01, 2.0) is not None
    z = f.zones[0]
    assert z.xs_m[2] == pytest.approx(4.0, abs=1e-6) and z.ys_m[2] == pytest.approx(4.0, abs=1e-6)
    e = refusal(poly(CMD_POLY_INC, pts, frame=GLOBAL))  # no origin to put it in metres
    assert e.result == mav.MAV_MISSION_ERROR and e.seq == 0


def test_path_breach_names_the_first_exit_and_how_far_out():
    f = build_fence(poly(CMD_POLY_INC, SQUARE))
    t = np.linspace(0.0, 1.0, 10001)
    xs = 2.0 + 2.3 * np.sin(np.pi * t)  # out through x = 4 up to 4.3, back in
    ys = 0.5 + 3.0 * t
    b = f.path_breach(xs, ys)
    assert b is not None and b.zone == "inclusion polygon 1"
    assert xs[b.index] > 4.0 and xs[b.index - 1] <= 4.0
    assert (b.x_m, b.y_m) == (xs[b.index], ys[b.index])
    assert b.outside_m == pytest.approx(0.3, abs=1e-4)
    assert b.describe("predicted path").startswith("predicted path leaves inclusion polygon 1 "
                                                   "at (4.00, ")
    assert b.describe().endswith("m, 0.30 m outside")
    assert f.path_breach(xs * 0.5 + 0.5, ys) is None
    assert f.path_breach([], []) is None and Fence().path_breach(xs, ys) is None


def test_path_breach_takes_the_earliest_zone():
    items = poly(CMD_POLY_INC, [(-9, -9), (-9, 9), (9, 9), (9, -9)]) + [
        circle(CMD_CIRCLE_EXC, 5.0, 0.0, 1.0)]
    f = build_fence(renumber(items))
    xs = np.linspace(0.0, 12.0, 1201)
    b = f.path_breach(xs, np.zeros_like(xs))
    assert b is not None and b.zone == "exclusion circle 1" and b.x_m == pytest.approx(4.01)
    assert b.outside_m == pytest.approx(1.0, abs=0.011)  # through the centre


def test_large_path_is_vectorised():
    f = build_fence(poly(CMD_POLY_INC, [(math.cos(a) * 10, math.sin(a) * 10)
                                        for a in np.linspace(0, 2 * math.pi, 100, endpoint=False)]))
    xs = np.linspace(-9.0, 9.0, 50_000)
    assert f.path_breach(xs, np.zeros_like(xs)) is None
    b = f.path_breach(xs * 1.2, np.zeros_like(xs))  # starts outside, at x = -10.8
    assert b is not None and b.index == 0 and b.outside_m == pytest.approx(0.8)
    b = f.path_breach(xs[::-1] * 1.2, np.zeros_like(xs))
    assert b is not None and b.index == 0 and b.x_m == pytest.approx(10.8)


def test_return_point_is_kept_and_one_only():
    ret = MissionItem(seq=0, frame=LOCAL, command=CMD_RETURN, x=1.0, y=1.0)
    f = build_fence(renumber([ret, *poly(CMD_POLY_INC, SQUARE)]))
    assert f.return_point == ret and len(f.zones) == 1 and len(f.items) == 5
    e = refusal([ret, *poly(CMD_POLY_INC, SQUARE), ret])
    assert e.result == mav.MAV_MISSION_INVALID and e.seq == 5 and "second return point" in str(e)


def test_only_a_return_point_is_an_empty_fence():
    f = build_fence([MissionItem(seq=0, frame=LOCAL, command=CMD_RETURN)])
    assert f.empty and f.point_breach(1e6, 0.0) is None


@pytest.mark.parametrize(("items", "seq", "result", "words"), [
    (poly(CMD_POLY_INC, SQUARE[:2]), 0, mav.MAV_MISSION_INVALID_PARAM1, "vertex count 2"),
    (poly(CMD_POLY_INC, SQUARE, count=3.5), 0, mav.MAV_MISSION_INVALID_PARAM1, "whole"),
    (poly(CMD_POLY_INC, SQUARE, count=5), 0, mav.MAV_MISSION_INVALID_PARAM1, "only 4 items"),
    (poly(CMD_POLY_INC, SQUARE)[:3] + poly(CMD_POLY_EXC, SQUARE), 3,
     mav.MAV_MISSION_INVALID_PARAM1, "vertex count inconsistent"),
    (poly(CMD_POLY_INC, SQUARE, count=4)[:2] + poly(CMD_POLY_INC, SQUARE, count=3)[:2], 2,
     mav.MAV_MISSION_INVALID_PARAM1, "vertex count inconsistent"),
    (poly(CMD_POLY_INC, [(0, 0), (4, 4), (0, 4), (4, 0)]), 0, mav.MAV_MISSION_INVALID,
     "crosses itself (edges 1 and 3)"),
    (poly(CMD_POLY_INC, [(0, 0), (1, 1), (2, 2)]), 0, mav.MAV_MISSION_INVALID, "no area"),
    (poly(CMD_POLY_INC, [(0, 0), (0, 4), (0, 2), (4, 0)]), 0, mav.MAV_MISSION_INVALID,
     "crosses itself"),  # an edge folding back over the one before
    (poly(CMD_POLY_INC, [(0, 0), (math.nan, 4), (4, 4)]), 1, mav.MAV_MISSION_INVALID_PARAM5_X,
     "not finite"),
    (poly(CMD_POLY_INC, [(0, 0), (0, math.inf), (4, 4)]), 1, mav.MAV_MISSION_INVALID_PARAM6_Y,
     "not finite"),
    (poly(CMD_POLY_INC, [(0, 0), (91, 4), (4, 4)], frame=GLOBAL), 1,
     mav.MAV_MISSION_INVALID_PARAM5_X, "latitude 91"),
    ([circle(CMD_CIRCLE_INC, 0, 0, 0.0)], 0, mav.MAV_MISSION_INVALID_PARAM1, "radius 0 m"),
    ([circle(CMD_CIRCLE_EXC, 0, 0, -2.0)], 0, mav.MAV_MISSION_INVALID_PARAM1, "radius -2 m"),
    ([circle(CMD_CIRCLE_EXC, 0, 0, math.nan)], 0, mav.MAV_MISSION_INVALID_PARAM1, "radius nan"),
    ([MissionItem(seq=0, frame=LOCAL, command=mav.MAV_CMD_NAV_WAYPOINT)], 0,
     mav.MAV_MISSION_UNSUPPORTED, "MAV_CMD_NAV_WAYPOINT (16) not supported in a fence"),
    ([circle(CMD_CIRCLE_INC, 0, 0, 1.0, frame=mav.MAV_FRAME_BODY_FRD)], 0,
     mav.MAV_MISSION_UNSUPPORTED_FRAME, "frame"),
])
def test_refusals_name_the_item_and_the_result(items, seq, result, words):
    e = refusal(items, HOME)
    assert (e.seq, e.result) == (seq, result), e
    assert words in str(e)
    assert e.refusal.startswith(f"Fence rejected: item {seq}: ")


def test_items_out_of_sequence():
    items = poly(CMD_POLY_INC, SQUARE)
    with pytest.raises(FenceError) as info:
        build_fence([items[0], items[2], items[1], items[3]])
    assert info.value.result == mav.MAV_MISSION_INVALID_SEQUENCE and info.value.seq == 1


def test_a_repeated_closing_vertex_is_tolerated():
    f = build_fence(poly(CMD_POLY_INC, [*SQUARE, SQUARE[0]]))
    assert len(f.zones[0].xs_m) == 4 and f.point_breach(2, 2) is None


def test_too_many_items():
    from vfo_rt.mission.fence import MAX_ITEMS

    items = [circle(CMD_CIRCLE_EXC, 100.0 + k, 0.0, 0.1, seq=k) for k in range(MAX_ITEMS + 1)]
    e = refusal(items)
    assert e.result == mav.MAV_MISSION_NO_SPACE and e.seq is None
    assert len(build_fence(items[:MAX_ITEMS]).zones) == MAX_ITEMS


def test_the_point_test_agrees_with_the_vectorised_one():
    rng = np.random.default_rng(3)
    star = [(math.cos(a) * (4 if k % 2 else 1.5), math.sin(a) * (4 if k % 2 else 1.5))
            for k, a in enumerate(np.linspace(0, 2 * math.pi, 14, endpoint=False))]
    items = poly(CMD_POLY_INC, star) + [circle(CMD_CIRCLE_EXC, 1.0, 1.0, 0.7, seq=14)]
    f = build_fence(items)
    xs, ys = rng.uniform(-5, 5, 3000), rng.uniform(-5, 5, 3000)
    xs[:14] = [p[0] for p in star]  # the vertices themselves: on the boundary
    ys[:14] = [p[1] for p in star]
    for z in f.zones:
        vec = z.signed_outside_m(xs, ys) > 0.0
        assert [z.breaks(x, y) for x, y in zip(xs, ys)] == list(vec)
    assert not any(f.zones[0].breaks(x, y) for x, y in star)


_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(
    [0.0, 1.0, 3.0, 4.0, -1.0, 255.0, 256.0, 1e300]))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.builds(
    lambda cmd, frame, p1, x, y: (cmd, frame, p1, x, y),
    st.sampled_from([CMD_POLY_INC, CMD_POLY_EXC, CMD_CIRCLE_INC, CMD_CIRCLE_EXC, CMD_RETURN, 16]),
    st.sampled_from([LOCAL, GLOBAL, mav.MAV_FRAME_GLOBAL_INT, 7]), _FLOATS, _FLOATS, _FLOATS),
    max_size=12))
def test_any_items_build_or_are_refused_and_a_built_fence_answers(rows):
    items = [MissionItem(seq=i, frame=f, command=c, param1=p1, x=x, y=y)
             for i, (c, f, p1, x, y) in enumerate(rows)]
    try:
        fence = build_fence(items, HOME)
    except FenceError as exc:
        assert exc.result != mav.MAV_MISSION_ACCEPTED
        return
    for x, y in ((0.0, 0.0), (1e6, -1e6), (2.0, 2.0)):
        assert fence.point_breach(x, y) in (None, *(f"{w} {z.name}" for z in fence.zones
                                                    for w in ("inside", "outside")))
    fence.path_breach(np.linspace(-5, 5, 50), np.linspace(5, -5, 50))
