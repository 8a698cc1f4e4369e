"""A QGroundControl .plan's geoFence <-> fence items (vfo_rt.mission.plan_fence via files)."""

from __future__ import annotations

import json

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.fence import build_fence
from vfo_rt.mission.files import (
    MissionFileError,
    format_plan,
    parse_plan,
    parse_plan_fence,
    read_plan_file,
    write_mission_file,
)
from vfo_rt.mission.items import MissionItem

HOME = [-35.363261, 149.16523, 584.0]
GEOFENCE = {
    "circles": [{"circle": {"center": [-35.3633, 149.1652], "radius": 5.5},
                 "inclusion": False, "version": 1}],
    "polygons": [
        {"inclusion": True, "polygon": [[-35.363, 149.165], [-35.363, 149.1655],
                                        [-35.3635, 149.1655], [-35.3635, 149.165]],
         "version": 1},
        {"inclusion": False, "polygon": [[-35.3631, 149.1651], [-35.3631, 149.1652],
                                         [-35.3632, 149.1651]], "version": 1},
    ],
    "breachReturn": [-35.3632, 149.1651, 10.0],
    "version": 2,
}


def plan_text(geo: object = GEOFENCE) -> str:
    doc = {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
           "mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 3,
                                  "autoContinue": True, "doJumpId": 1,
                                  "params": [0, 0, 0, None, -35.3632, 149.1653, 0]}],
                       "plannedHomePosition": HOME, "version": 2},
           "rallyPoints": {"points": [], "version": 2}}
    if geo is not None:
        doc["geoFence"] = geo
    return json.dumps(doc)


def test_geofence_becomes_fence_items_as_a_ground_station_uploads_them():
    rows = parse_plan_fence(plan_text())
    assert [r.command for r in rows] == [5001] * 4 + [5002] * 3 + [5004, 5000]
    assert all(r.mission_type == mav.MAV_MISSION_TYPE_FENCE and r.frame == 0 for r in rows)
    assert [r.seq for r in rows] == list(range(9))
    assert [r.param1 for r in rows[:7]] == [4.0] * 4 + [3.0] * 3
    assert (rows[7].param1, rows[7].x, rows[7].y) == (5.5, -35.3633, 149.1652)
    assert (rows[8].x, rows[8].y, rows[8].z) == (-35.3632, 149.1651, 10.0)
    f = build_fence(rows, (HOME[0], HOME[1]))  # and the service's geometry takes them
    assert [z.name for z in f.zones] == ["inclusion polygon 1", "exclusion polygon 1",
                                         "exclusion circle 1"]
    assert f.return_point == rows[8]


def test_round_trip_through_format_plan(tmp_path):
    text = plan_text()
    fence = parse_plan_fence(text)
    again = json.loads(format_plan(parse_plan(text), 0.4, fence))
    assert again["geoFence"] == GEOFENCE
    path = tmp_path / "x.plan"
    write_mission_file(path, parse_plan(text), 0.4, fence)
    items, fence2 = read_plan_file(path)
    assert fence2 == fence and len(items) == 2


def test_no_geofence_or_version_1_is_no_fence_and_wpl_carries_none(tmp_path):
    assert parse_plan_fence(plan_text(None)) == []
    assert parse_plan_fence(plan_text({"version": 1, "polygon": [[1, 2]]})) == []
    assert json.loads(format_plan(parse_plan(plan_text())))["geoFence"] == {
        "circles": [], "polygons": [], "version": 2}
    wpl = tmp_path / "m.waypoints"
    wpl.write_text("QGC WPL 110\n0\t0\t1\t16\t0\t0\t0\t0\t0\t0\t0\t1\n")
    assert read_plan_file(wpl)[1] is None


@pytest.mark.parametrize(("geo", "words"), [
    ({"version": 3, "polygons": [], "circles": []}, "geoFence version 3"),
    ({"version": 2, "circles": []}, "geoFence.polygons must be a list"),
    ({"version": 2, "polygons": [{"polygon": [[1, 2]], "version": 1}], "circles": []},
     "polygons[0].inclusion must be true or false"),
    ({"version": 2, "polygons": [{"polygon": [[1, "x"]], "inclusion": True}], "circles": []},
     "polygons[0].polygon[0] must be a number"),
    ({"version": 2, "polygons": [{"polygon": [[1, 2, 3]], "inclusion": True}], "circles": []},
     "polygons[0].polygon[0] must be a list of 2 numbers"),
    ({"version": 2, "polygons": [], "circles": [{"inclusion": True, "version": 1}]},
     "circles[0].circle must be an object"),
    ({"version": 2, "polygons": [], "circles": [{"circle": {"center": [1, 2]}, "inclusion": True,
                                                  "version": 7}]}, "circles[0].version 7"),
    ({**GEOFENCE, "breachReturn": [1, 2]}, "breachReturn must be a list of 3 numbers"),
])
def test_syntax_errors_say_where(geo, words):
    with pytest.raises(MissionFileError) as info:
        parse_plan_fence(plan_text(geo), "f.plan")
    assert words in str(info.value) and str(info.value).startswith("f.plan: ")


def test_writing_refuses_what_a_plan_cannot_hold():
    local = [MissionItem(seq=0, frame=mav.MAV_FRAME_LOCAL_NED, command=5003, param1=2.0)]
    with pytest.raises(MissionFileError, match="latitude/longitude only"):
        format_plan(parse_plan(plan_text()), 0.4, local)
    torn = parse_plan_fence(plan_text())[:3]  # a 4-vertex polygon missing a vertex
    with pytest.raises(MissionFileError, match="not whole"):
        format_plan(parse_plan(plan_text()), 0.4, torn)
