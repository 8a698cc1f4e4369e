"""A QGroundControl `.plan`'s `geoFence` object <-> MAV_MISSION_TYPE_FENCE items.

The keys are QGC's (GeoFenceController, QGCFencePolygon / QGCMapPolygon, QGCFenceCircle /
QGCMapCircle): geoFence {version 2, polygons [{polygon: [[lat, lon], ...], inclusion, version
1}], circles [{circle: {center: [lat, lon], radius}, inclusion, version 1}], breachReturn
[lat, lon, alt] (optional)}. QGC ignores a version 1 (or unversioned) geoFence; so do we.
Items are made as a ground station uploads them: MAV_FRAME_GLOBAL, the polygons' vertices
(param1 = vertex count), then the circles (param1 = radius), then the return point. Errors
are ValueErrors saying where; `files` names the file.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.items import GLOBAL_FRAMES, MissionItem

GEOFENCE_VERSION = 2
ZONE_VERSION = 1  # of each polygon and circle
_FENCE = mav.MAV_MISSION_TYPE_FENCE
_POLY = {True: mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
         False: mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION}
_CIRCLE = {True: mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
           False: mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
_RETURN = mav.MAV_CMD_NAV_FENCE_RETURN_POINT


def _number(value: object, what: str) -> float:
    if value is None:  # QGC writes NaN as null
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{what} must be a number, got {value!r}")
    return float(value)


def _numbers(value: object, what: str, n: int = 2) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{what} must be a list of {n} numbers, got {value!r}")
    return [_number(v, what) for v in value]


def _inclusion(zone: object, what: str) -> bool:
    if not isinstance(zone, dict):
        raise ValueError(f"{what} must be an object")
    inc = zone.get("inclusion")
    if not isinstance(inc, bool):
        raise ValueError(f"{what}.inclusion must be true or false, got {inc!r}")
    if zone.get("version", ZONE_VERSION) != ZONE_VERSION:
        raise ValueError(f"{what}.version {zone.get('version')!r} not supported "
                         f"(QGC writes {ZONE_VERSION})")
    return inc


def geofence_items(geo: object) -> list[MissionItem]:
    """A geoFence object (or None) -> fence items, seq from 0."""
    if not isinstance(geo, dict) or geo.get("version", 1) == 1:
        return []
    if geo.get("version") != GEOFENCE_VERSION:
        raise ValueError(f"geoFence version {geo.get('version')!r} not supported "
                         f"(version {GEOFENCE_VERSION})")
    for key in ("polygons", "circles"):
        if not isinstance(geo.get(key), list):
            raise ValueError(f"geoFence.{key} must be a list")
    rows: list[MissionItem] = []

    def add(command: int, lat: float, lon: float, p1: float = 0.0, alt: float = 0.0) -> None:
        rows.append(MissionItem(seq=len(rows), frame=mav.MAV_FRAME_GLOBAL, command=command,
                                param1=p1, x=lat, y=lon, z=alt, mission_type=_FENCE))

    for k, zone in enumerate(geo["polygons"]):
        what = f"geoFence.polygons[{k}]"
        inc = _inclusion(zone, what)
        pts = zone.get("polygon")
        if not isinstance(pts, list):
            raise ValueError(f"{what}.polygon must be a list of [lat, lon]")
        for j, pt in enumerate(pts):
            lat, lon = _numbers(pt, f"{what}.polygon[{j}]")
            add(_POLY[inc], lat, lon, float(len(pts)))
    for k, zone in enumerate(geo["circles"]):
        what = f"geoFence.circles[{k}]"
        inc = _inclusion(zone, what)
        circle = zone.get("circle")
        if not isinstance(circle, dict):
            raise ValueError(f"{what}.circle must be an object")
        lat, lon = _numbers(circle.get("center"), f"{what}.circle.center")
        add(_CIRCLE[inc], lat, lon, _number(circle.get("radius"), f"{what}.circle.radius"))
    if "breachReturn" in geo:
        lat, lon, alt = _numbers(geo["breachReturn"], "geoFence.breachReturn", 3)
        add(_RETURN, lat, lon, alt=alt)
    return rows


def geofence_json(fence: Iterable[MissionItem]) -> dict:
    """Fence items -> a geoFence object. Items must be in a global frame (a .plan holds
    latitude/longitude) and each polygon whole (param1 consecutive vertices)."""
    rows = list(fence)
    polygons: list[dict] = []
    circles: list[dict] = []
    out: dict = {"circles": circles, "polygons": polygons, "version": GEOFENCE_VERSION}
    k = 0
    while k < len(rows):
        it = rows[k]
        if it.frame not in GLOBAL_FRAMES:
            raise ValueError(f"fence item {k} is in frame {it.frame}: a .plan holds "
                             "latitude/longitude only")
        if it.command in _POLY.values():
            n = int(it.param1) if math.isfinite(it.param1) and it.param1 >= 1 else 1
            group = rows[k:k + n]
            if len(group) < n or any(v.command != it.command for v in group):
                raise ValueError(f"fence item {k}: its polygon of {n} vertices is not whole")
            polygons.append({"inclusion": it.command == _POLY[True],
                             "polygon": [[v.x, v.y] for v in group], "version": ZONE_VERSION})
            k += n
            continue
        if it.command in _CIRCLE.values():
            circles.append({"circle": {"center": [it.x, it.y], "radius": it.param1},
                            "inclusion": it.command == _CIRCLE[True], "version": ZONE_VERSION})
        elif it.command == _RETURN:
            out["breachReturn"] = [it.x, it.y, it.z]
        else:
            raise ValueError(f"fence item {k}: command {it.command} has no place in a geoFence")
        k += 1
    return out
