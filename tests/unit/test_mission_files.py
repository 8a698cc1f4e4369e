"""Mission files: the shipped paper missions, WPL / .plan parsing and errors, round trips, and
interoperability with pymavlink's mavwp loader."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavwp
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.files import (
    MissionFileError,
    builtin_mission,
    format_float,
    format_plan,
    format_wpl,
    parse_plan,
    parse_wpl,
    read_mission_file,
    resolve_mission,
    write_mission_file,
)
from vfo_rt.mission.items import MissionItem

PAPER_WPS = [(-2.0, 3.0), (-1.0, 1.0), (0.0, 1.5), (1.0, 1.0), (1.5, 1.5)]
FINAL_YAW_DEG = 89.954374  # 1.57 rad
NUMS = ("param1", "param2", "param3", "param4", "x", "y", "z")


def _nav(items: list[MissionItem]) -> list[MissionItem]:
    return [it for it in items[1:] if it.command == mav.MAV_CMD_NAV_WAYPOINT]


def _same_float(a: float, b: float) -> bool:
    return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))


def _same(a: MissionItem, b: MissionItem) -> bool:
    ints = ("seq", "frame", "command", "current", "autocontinue", "mission_type")
    return all(getattr(a, n) == getattr(b, n) for n in ints) and all(
        _same_float(getattr(a, n), getattr(b, n)) for n in NUMS
    )


# --- shipped missions ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["simA", "simB"])
def test_paper_missions_positions_and_params(name: str) -> None:
    items = read_mission_file(builtin_mission(name))
    home = items[0]
    assert (home.seq, home.frame, home.command) == (0, mav.MAV_FRAME_LOCAL_NED, 16)
    assert (home.x, home.y, home.z) == (-4.0, 3.5, 0.0)
    nav = _nav(items)
    assert [(it.x, it.y) for it in nav] == PAPER_WPS
    assert all(it.frame == mav.MAV_FRAME_LOCAL_NED and it.z == 0.0 for it in nav)
    assert all(it.param2 == 0.005 for it in nav)
    assert [it.param4 for it in nav] == [0.0] * 4 + [FINAL_YAW_DEG]
    assert math.isclose(math.radians(nav[-1].param4), 1.57, abs_tol=1e-6)
    assert [it.seq for it in items] == list(range(len(items)))


def test_sima_has_only_waypoints() -> None:
    items = read_mission_file(builtin_mission("simA"))
    assert len(items) == 6
    assert all(it.command == mav.MAV_CMD_NAV_WAYPOINT for it in items)


def test_simb_reverses_segments_2_and_3() -> None:
    items = read_mission_file(builtin_mission("SIMB"))
    # Walk the rows as the vehicle does: DO_SET_REVERSE applies to the way-points after it.
    reverse, driven = False, []
    for it in items[1:]:
        if it.command == mav.MAV_CMD_DO_SET_REVERSE:
            reverse = bool(it.param1)
        else:
            driven.append(reverse)
    assert driven == [False, True, True, False, False]
    rev = [it for it in items if it.command == mav.MAV_CMD_DO_SET_REVERSE]
    assert [(it.seq, it.param1) for it in rev] == [(2, 1.0), (5, 0.0)]


def test_shipped_files_are_in_canonical_form() -> None:
    for name in ("simA", "simB"):
        path = builtin_mission(name)
        assert format_wpl(read_mission_file(path)) == path.read_text()


def test_resolve_mission(tmp_path: Path) -> None:
    assert resolve_mission("sima") == builtin_mission("simA")
    own = tmp_path / "simA"
    own.write_text("QGC WPL 110\n")
    assert resolve_mission(own) == own  # an existing file beats a built-in name
    with pytest.raises(FileNotFoundError, match="simA, simB"):
        resolve_mission(tmp_path / "nope.waypoints")
    with pytest.raises(LookupError):
        builtin_mission("simC")


# --- WPL parsing -----------------------------------------------------------------------------

ROW0 = "0\t0\t1\t16\t0\t0\t0\t0\t-4.0\t3.5\t0\t1"


def _err(text: str) -> MissionFileError:
    with pytest.raises(MissionFileError) as info:
        parse_wpl(text, "simA.waypoints")
    return info.value


def test_lenient_whitespace_nan_comments_and_crlf() -> None:
    text = "QGC WPL 110\r\n0 0 1 16  0 0 0 nan -4.0 3.5 0 1\r\n\r\n# note\r\n1\t0\t1\t16 0 0 0 0 1 2 3 1\r\n"
    items = parse_wpl(text)
    assert len(items) == 2 and math.isnan(items[0].param4) and items[1].z == 3.0


def test_error_bad_header() -> None:
    e = _err("QGC WPL 100\n" + ROW0 + "\n")
    assert (e.line, str(e)) == (
        1,
        "simA.waypoints:1: expected header 'QGC WPL 110', got 'QGC WPL 100'",
    )
    assert _err("").line == 1


def test_error_field_count_with_line_number() -> None:
    e = _err(f"QGC WPL 110\n{ROW0}\n1\t0\t1\t16\t0\t0\t0\t0\t1\t2\t3\n")
    assert str(e) == "simA.waypoints:3: expected 12 fields, got 11"
    assert (e.line, e.reason, e.item) == (3, "expected 12 fields, got 11", None)


def test_error_line_counts_blank_lines() -> None:
    assert _err(f"QGC WPL 110\n{ROW0}\n\n1 0 1 16 0 0 0 0 1 2\n").line == 4


@pytest.mark.parametrize(
    ("row", "reason"),
    [
        ("1 0 1 16 0 0 0 0 abc 2 3 1", "x is not a number: 'abc'"),
        ("1 0 1 16 zero 0 0 0 1 2 3 1", "param1 is not a number: 'zero'"),
        ("1 0 1.5 16 0 0 0 0 1 2 3 1", "frame must be an integer, got '1.5'"),
        ("1 0 1 -16 0 0 0 0 1 2 3 1", "command -16 out of range 0..65535"),
        ("1 0 256 16 0 0 0 0 1 2 3 1", "frame 256 out of range 0..255"),
        ("1 0 1 16 0 0 0 0 1 2 3 x", "autocontinue must be an integer, got 'x'"),
        ("2 0 1 16 0 0 0 0 1 2 3 1", "seq 2 out of order, expected 1"),
        ("0 0 1 16 0 0 0 0 1 2 3 1", "seq 0 out of order, expected 1"),
    ],
)
def test_error_row_reasons(row: str, reason: str) -> None:
    e = _err(f"QGC WPL 110\n{ROW0}\n{row}\n")
    assert (e.line, e.reason) == (3, reason)


def test_reader_keeps_semantically_odd_values() -> None:
    # NaN coordinates and unknown commands are the validator's business, not the reader's.
    items = parse_wpl("QGC WPL 110\n0 0 1 31000 0 0 0 0 nan nan 0 1\n")
    assert items[0].command == 31000 and math.isnan(items[0].x)


def test_read_file_error_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "simA.waypoints"
    bad.write_text(f"QGC WPL 110\n{ROW0}\n1 0 1 16\n")
    with pytest.raises(MissionFileError, match=r"simA\.waypoints:3: expected 12 fields, got 4"):
        read_mission_file(bad)


def test_format_float_is_shortest_and_positional() -> None:
    assert [format_float(v) for v in (0.0, 0.005, 1e-05, -1e-7, 1e20, math.nan, -math.inf)] == [
        "0.0",
        "0.005",
        "0.00001",
        "-0.0000001",
        "100000000000000000000",
        "nan",
        "-inf",
    ]


# --- .plan -----------------------------------------------------------------------------------


def _plan(items: list[dict], home: list | None = None) -> str:
    home = [47.1, 8.5, 400.0] if home is None else home
    mission = {"items": items, "plannedHomePosition": home, "version": 2}
    return json.dumps({"fileType": "Plan", "mission": mission, "version": 1})


def _simple(command: int = 16, params: list | None = None, **extra) -> dict:
    params = [0, 0.5, 0, None, 47.2, 8.6, 10] if params is None else params
    return {
        "type": "SimpleItem",
        "command": command,
        "frame": 3,
        "params": params,
        "autoContinue": True,
        "doJumpId": extra.pop("doJumpId", 1),
        **extra,
    }


def test_plan_home_becomes_row_0_and_null_is_nan() -> None:
    items = parse_plan(_plan([_simple()]))
    home, wp = items
    assert (home.seq, home.frame, home.command, home.x, home.y, home.z) == (
        0,
        mav.MAV_FRAME_GLOBAL,
        16,
        47.1,
        8.5,
        400.0,
    )
    assert (wp.seq, wp.frame, wp.param2, wp.x, wp.y, wp.z, wp.autocontinue) == (
        1,
        3,
        0.5,
        47.2,
        8.6,
        10.0,
        1,
    )
    assert math.isnan(wp.param4)


def test_plan_complex_item_refused_with_index_and_type() -> None:
    survey = {"type": "ComplexItem", "complexItemType": "survey", "version": 5}
    with pytest.raises(MissionFileError) as info:
        parse_plan(_plan([_simple(), survey]), "field.plan")
    e = info.value
    assert (e.item, e.line) == (1, None)
    assert "field.plan: mission.items[1]" in str(e) and "'survey'" in str(e)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{not json", "invalid JSON"),
        (json.dumps({"fileType": "Mission"}), "fileType"),
        (_plan([_simple(params=[0, 0, 0])]), "params must be a list of 7"),
        (_plan([_simple(command="16")]), "command must be an integer"),
        (_plan([_simple(command=True)]), "command must be an integer"),
        (_plan([_simple(params=[0, 0, 0, "x", 1, 2, 3])]), "params[3] must be a number"),
        (_plan([_simple()], home=[1, 2]), "plannedHomePosition"),
        (_plan([{"type": "Foo"}]), "unknown item type 'Foo'"),
    ],
)
def test_plan_errors(text: str, needle: str) -> None:
    with pytest.raises(MissionFileError, match=None) as info:
        parse_plan(text)
    assert needle in str(info.value)


def test_plan_do_jump_targets_are_mapped_from_jump_ids_to_seq() -> None:
    jump = _simple(177, [11, 2, 0, 0, 0, 0, 0], doJumpId=12)
    items = parse_plan(_plan([_simple(doJumpId=10), _simple(doJumpId=11), jump]))
    assert items[3].param1 == 2.0  # doJumpId 11 is row 2


def test_read_mission_file_dispatches_on_content(tmp_path: Path) -> None:
    odd = tmp_path / "mission.txt"
    odd.write_text(_plan([_simple()]))
    assert len(read_mission_file(odd)) == 2
    plan = tmp_path / "m.plan"
    items = read_mission_file(builtin_mission("simB"))
    write_mission_file(plan, items)
    assert json.loads(plan.read_text())["fileType"] == "Plan"
    back = read_mission_file(plan)
    assert [(b.command, b.x, b.y, b.param1, b.param4) for b in back[1:]] == [
        (i.command, i.x, i.y, i.param1, i.param4) for i in items[1:]
    ]


def test_plan_refuses_to_write_infinity() -> None:
    with pytest.raises(MissionFileError):
        format_plan([MissionItem(0, 0, 16), MissionItem(1, 1, 16, param1=math.inf)])


# --- round trips -----------------------------------------------------------------------------

_any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@st.composite
def _items(draw: st.DrawFn, nums: st.SearchStrategy[float], nan_ok: bool) -> list[MissionItem]:
    n = draw(st.integers(0, 8))
    out = []
    for seq in range(n):
        frame = draw(
            st.sampled_from(
                [
                    mav.MAV_FRAME_LOCAL_NED,
                    mav.MAV_FRAME_GLOBAL,
                    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    mav.MAV_FRAME_MISSION,
                ]
            )
        )
        if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            x, y = draw(st.floats(-90, 90)), draw(st.floats(-180, 180))
        else:
            x, y = draw(_finite), draw(_finite)
        p = [draw(nums | st.just(math.nan)) if nan_ok else draw(nums) for _ in range(4)]
        out.append(
            MissionItem(
                seq=seq,
                frame=frame,
                command=draw(st.integers(0, 0xFFFF)),
                current=draw(st.integers(0, 1)),
                autocontinue=draw(st.integers(0, 1)),
                param1=p[0],
                param2=p[1],
                param3=p[2],
                param4=p[3],
                x=x,
                y=y,
                z=draw(nums),
            )
        )
    return out


@settings(max_examples=60, deadline=None)
@given(_items(_any_float, nan_ok=True))
def test_wpl_round_trip_is_exact(items: list[MissionItem]) -> None:
    back = parse_wpl(format_wpl(items))
    assert len(back) == len(items) and all(map(_same, back, items))


@settings(max_examples=60, deadline=None)
@given(_items(_finite, nan_ok=True))
def test_plan_round_trip_is_exact_except_home_row(items: list[MissionItem]) -> None:
    back = parse_plan(format_plan(items))
    if not items:
        assert len(back) == 1  # a .plan always has a home
        return
    # Row 0 keeps only its position (plannedHomePosition); .plan has no `current`.
    home = items[0]
    expect = [MissionItem(0, mav.MAV_FRAME_GLOBAL, 16, x=home.x, y=home.y, z=home.z)]
    expect += [MissionItem(**{**_fields(it), "current": 0}) for it in items[1:]]
    assert len(back) == len(expect) and all(map(_same, back, expect))


def _fields(it: MissionItem) -> dict:
    names = ("seq", "frame", "command", "current", "autocontinue", *NUMS, "mission_type")
    return {n: getattr(it, n) for n in names}


# --- pymavlink mavwp interoperability --------------------------------------------------------


def _awkward_mission() -> list[MissionItem]:
    items = read_mission_file(builtin_mission("simB"))
    return [
        *items,
        MissionItem(
            len(items),
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            16,
            param1=2.5,
            param4=math.nan,
            x=-35.3632621,
            y=149.1652374,
            z=584.09,
        ),
    ]


def test_mavwp_reads_our_files(tmp_path: Path) -> None:
    ours = _awkward_mission()
    path = tmp_path / "ours.waypoints"
    write_mission_file(path, ours)
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(path)) == len(ours)
    for it in ours:
        w = loader.wp(it.seq)
        assert (w.seq, w.frame, w.command, w.current, w.autocontinue) == (
            it.seq,
            it.frame,
            it.command,
            it.current,
            it.autocontinue,
        )
        assert all(_same_float(getattr(w, n), getattr(it, n)) for n in NUMS)


def test_we_read_mavwp_files(tmp_path: Path) -> None:
    ours = _awkward_mission()
    loader = mavwp.MAVWPLoader()
    for it in ours:
        loader.add(
            mav.MAVLink_mission_item_message(
                1,
                1,
                it.seq,
                it.frame,
                it.command,
                it.current,
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x,
                it.y,
                it.z,
            )
        )
    path = tmp_path / "mavwp.waypoints"
    loader.save(str(path))
    back = read_mission_file(path)
    assert len(back) == len(ours)
    for b, it in zip(back, ours, strict=True):
        assert (b.seq, b.frame, b.command, b.current, b.autocontinue) == (
            it.seq,
            it.frame,
            it.command,
            it.current,
            it.autocontinue,
        )
        for n in NUMS:  # mavwp writes %f: 6 decimals
            x, y = getattr(b, n), getattr(it, n)
            assert (math.isnan(x) and math.isnan(y)) or abs(x - y) <= 5e-7
