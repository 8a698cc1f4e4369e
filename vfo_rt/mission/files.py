"""Mission files: QGC WPL 110 text and QGroundControl `.plan` JSON, to and from `MissionItem`s.

The reader checks syntax only (header, field count, numbers, integer ranges, consecutive seq)
and keeps exactly what the file says; whether a mission makes sense (NaN coordinates,
unsupported commands, way-points far from home) is `vfo_rt.mission.route.check_mission`'s call,
which every tool runs on what the reader gives, as the service runs it on an upload.

A `.plan`'s `geoFence` (QGroundControl's version 2: `polygons` [{polygon: [[lat, lon], ...],
inclusion, version 1}], `circles` [{circle: {center: [lat, lon], radius}, inclusion, version
1}], optional `breachReturn` [lat, lon, alt]) is read as MAV_MISSION_TYPE_FENCE items
(`read_plan_file`, `parse_plan_fence`) and written back by `format_plan(..., fence=)`; the
mapping is `vfo_rt.mission.plan_fence`'s.

Floats are written as the shortest decimal that reads back to the same double, in positional
notation (no exponent, which some ground stations do not parse). That is lossless, unlike the
`%f` (6 decimals, ~0.1 m in latitude) that pymavlink's `mavwp` writes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import replace
from decimal import Decimal
from importlib import resources
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.plan_fence import geofence_items, geofence_json
from vfo_rt.mission.route import CMD_SPEED, RouteSettings

WPL_HEADER = "QGC WPL 110"
_WPL_FIELDS = 12
# Integer fields of a WPL row: (column, name, max). Ranges are the MAVLink wire types.
_WPL_INTS = (
    (0, "seq", 0xFFFF),
    (1, "current", 0xFF),
    (2, "frame", 0xFF),
    (3, "command", 0xFFFF),
    (11, "autocontinue", 0xFF),
)
_PLAN_VERSION = 2
_MAV_AUTOPILOT_ARDUPILOTMEGA = 3
_MAV_TYPE_GROUND_ROVER = 10


class MissionFileError(ValueError):
    """A mission file that cannot be read. `line` (1-based, WPL) or `item` (index into the
    .plan's mission.items) says where, `reason` says what."""

    def __init__(
        self, source: str, reason: str, *, line: int | None = None, item: int | None = None
    ) -> None:
        self.source = source
        self.reason = reason
        self.line = line
        self.item = item
        if line is not None:
            where = f"{source}:{line}"
        elif item is not None:
            where = f"{source}: mission.items[{item}]"
        else:
            where = source
        super().__init__(f"{where}: {reason}")


# --- numbers ---------------------------------------------------------------------------------


def format_float(value: float) -> str:
    """Shortest round-tripping decimal, never in exponent form ("1e-05" -> "0.00001")."""
    v = float(value)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    text = repr(v)
    if "e" in text or "E" in text:
        text = format(Decimal(text), "f")
    return text


def _parse_int(text: str, name: str, maximum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {text!r}") from None
    if not 0 <= value <= maximum:
        raise ValueError(f"{name} {value} out of range 0..{maximum}")
    return value


def _parse_float(text: str, name: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{name} is not a number: {text!r}") from None


# --- QGC WPL 110 -----------------------------------------------------------------------------


def parse_wpl(text: str, source: str = "<wpl>") -> list[MissionItem]:
    """QGC WPL 110 text -> items. Separators may be any whitespace (tools differ); blank lines
    and '#' lines (which pymavlink's mavwp accepts as comments) are skipped."""
    lines = text.lstrip("\ufeff").splitlines()
    if not lines or lines[0].strip() != WPL_HEADER:
        got = lines[0].strip() if lines else ""
        raise MissionFileError(source, f"expected header {WPL_HEADER!r}, got {got!r}", line=1)
    items: list[MissionItem] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != _WPL_FIELDS:
            raise MissionFileError(
                source, f"expected {_WPL_FIELDS} fields, got {len(fields)}", line=lineno
            )
        try:
            seq, current, frame, command, autocontinue = (
                _parse_int(fields[col], name, top) for col, name, top in _WPL_INTS
            )
            p1, p2, p3, p4, x, y, z = (
                _parse_float(fields[col], name)
                for col, name in zip(
                    range(4, 11),
                    ("param1", "param2", "param3", "param4", "x", "y", "z"),
                    strict=True,
                )
            )
        except ValueError as exc:
            raise MissionFileError(source, str(exc), line=lineno) from None
        if seq != len(items):
            raise MissionFileError(
                source, f"seq {seq} out of order, expected {len(items)}", line=lineno
            )
        items.append(
            MissionItem(
                seq=seq,
                frame=frame,
                command=command,
                current=current,
                autocontinue=autocontinue,
                param1=p1,
                param2=p2,
                param3=p3,
                param4=p4,
                x=x,
                y=y,
                z=z,
            )
        )
    return items


def format_wpl(items: Iterable[MissionItem]) -> str:
    """Items -> QGC WPL 110 text, TAB-separated, rows renumbered from 0 in the given order."""
    rows = [WPL_HEADER]
    for seq, it in enumerate(items):
        nums = (it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
        rows.append(
            "\t".join(
                [
                    str(seq),
                    str(it.current),
                    str(it.frame),
                    str(it.command),
                    *map(format_float, nums),
                    str(it.autocontinue),
                ]
            )
        )
    return "\n".join(rows) + "\n"


# --- QGroundControl .plan --------------------------------------------------------------------


def _plan_number(value: object, what: str) -> float:
    if value is None:  # QGC writes NaN params as null (JSON has no NaN)
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{what} must be a number or null, got {value!r}")
    return float(value)


def _plan_int(item: dict, key: str, maximum: int) -> int:
    value = item.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{key} must be an integer, got {value!r}")
    if not 0 <= value <= maximum:
        raise ValueError(f"{key} {value} out of range 0..{maximum}")
    return value


def _plan_simple(item: dict, seq: int) -> MissionItem:
    command = _plan_int(item, "command", 0xFFFF)
    frame = _plan_int(item, "frame", 0xFF)
    params = item.get("params")
    if not isinstance(params, list) or len(params) != 7:
        raise ValueError(f"params must be a list of 7 values, got {params!r}")
    p = [_plan_number(v, f"params[{i}]") for i, v in enumerate(params)]
    auto = item.get("autoContinue", True)
    if not isinstance(auto, bool):
        raise ValueError(f"autoContinue must be true or false, got {auto!r}")
    return MissionItem(
        seq=seq,
        frame=frame,
        command=command,
        autocontinue=int(auto),
        param1=p[0],
        param2=p[1],
        param3=p[2],
        param4=p[3],
        x=p[4],
        y=p[5],
        z=p[6],
    )


def parse_plan(text: str, source: str = "<plan>") -> list[MissionItem]:
    """QGroundControl .plan JSON -> items; plannedHomePosition becomes row 0 (GLOBAL, NAV_WAYPOINT)
    as ArduPilot numbers it. Only SimpleItems: ComplexItems (survey, corridor scan, ...) are
    generated by QGC at upload time and are refused."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionFileError(source, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionFileError(source, 'not a QGroundControl plan (fileType is not "Plan")')
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise MissionFileError(source, "no mission.items list")
    home = mission.get("plannedHomePosition")
    try:
        if not isinstance(home, list) or len(home) != 3:
            raise ValueError(f"must be [lat, lon, alt], got {home!r}")
        lat, lon, alt = (_plan_number(v, "plannedHomePosition") for v in home)
    except ValueError as exc:
        raise MissionFileError(source, f"plannedHomePosition {exc}") from None
    rows = [
        MissionItem(
            seq=0, frame=mav.MAV_FRAME_GLOBAL, command=mav.MAV_CMD_NAV_WAYPOINT, x=lat, y=lon, z=alt
        )
    ]
    jump_ids: dict[int, int] = {}
    for index, item in enumerate(mission["items"]):
        kind = item.get("type") if isinstance(item, dict) else None
        if kind == "ComplexItem":
            raise MissionFileError(
                source,
                f"ComplexItem {item.get('complexItemType', '?')!r} is not supported; "
                "only SimpleItem rows can be loaded",
                item=index,
            )
        if kind != "SimpleItem":
            raise MissionFileError(source, f"unknown item type {kind!r}", item=index)
        try:
            rows.append(_plan_simple(item, len(rows)))
        except ValueError as exc:
            raise MissionFileError(source, str(exc), item=index) from None
        if isinstance(item.get("doJumpId"), int):
            jump_ids[item["doJumpId"]] = len(rows) - 1
    # DO_JUMP targets a doJumpId in a .plan and a seq on the wire; QGC maps them at upload.
    for i, row in enumerate(rows):
        if row.command == mav.MAV_CMD_DO_JUMP and row.param1 in jump_ids:
            rows[i] = replace(row, param1=float(jump_ids[int(row.param1)]))
    return rows


def parse_plan_fence(text: str, source: str = "<plan>") -> list[MissionItem]:
    """A .plan's geoFence -> fence items (seq from 0, MAV_MISSION_TYPE_FENCE); [] for a plan
    without one. Syntax only: whether the fence makes sense is vfo_rt.mission.fence's call."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionFileError(source, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    try:
        return geofence_items(doc.get("geoFence") if isinstance(doc, dict) else None)
    except ValueError as exc:
        raise MissionFileError(source, str(exc)) from None


def _json_number(value: float) -> float | None:
    return None if math.isnan(value) else value


def mission_cruise_speed(items: Iterable[MissionItem], default_mps: float | None = None) -> float:
    """The speed the mission starts driving at: its first DO_CHANGE_SPEED, else `default_mps`
    (the vehicle's WP_SPEED), else WP_SPEED's default."""
    for it in items:
        if it.command == CMD_SPEED and math.isfinite(it.param2) and it.param2 > 0.0:
            return float(it.param2)
    return RouteSettings().u2_mps if default_mps is None else default_mps


def _geofence(fence: Iterable[MissionItem]) -> dict:
    try:
        return geofence_json(fence)
    except ValueError as exc:
        raise MissionFileError("<plan>", str(exc)) from None


def format_plan(items: Iterable[MissionItem], cruise_speed_mps: float | None = None,
                fence: Iterable[MissionItem] = ()) -> str:
    """Items -> .plan JSON. Row 0 is the home: only its x/y/z survive (plannedHomePosition).
    doJumpId = seq, so DO_JUMP param1 needs no mapping. `current` has no place in a .plan.
    cruiseSpeed is `mission_cruise_speed(items, cruise_speed_mps)`; `fence` items go to
    geoFence (see plan_fence.geofence_json)."""
    rows = list(items)
    speed_mps = mission_cruise_speed(rows, cruise_speed_mps)
    home = rows[0] if rows else MissionItem(seq=0, frame=0, command=mav.MAV_CMD_NAV_WAYPOINT)
    plan_items = [
        {
            "autoContinue": bool(it.autocontinue),
            "command": it.command,
            "doJumpId": seq,
            "frame": it.frame,
            "params": [
                _json_number(v)
                for v in (it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z)
            ],
            "type": "SimpleItem",
        }
        for seq, it in enumerate(rows[1:], start=1)
    ]
    doc = {
        "fileType": "Plan",
        "geoFence": _geofence(fence),
        "groundStation": "vfo-rt",
        "mission": {
            # QGC uses the speeds only for time estimates; it expects both keys (a rover
            # does not hover, so hoverSpeed repeats the cruise speed).
            "cruiseSpeed": speed_mps,
            "firmwareType": _MAV_AUTOPILOT_ARDUPILOTMEGA,
            "hoverSpeed": speed_mps,
            "items": plan_items,
            "plannedHomePosition": [_json_number(v) for v in (home.x, home.y, home.z)],
            "vehicleType": _MAV_TYPE_GROUND_ROVER,
            "version": _PLAN_VERSION,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    try:
        return json.dumps(doc, indent=4, allow_nan=False) + "\n"
    except ValueError:
        raise MissionFileError("<plan>", "infinite values cannot be written to a .plan") from None


# --- files -----------------------------------------------------------------------------------


def read_mission_file(path: str | Path) -> list[MissionItem]:
    """Read WPL or .plan, chosen by content (a JSON object is a plan), not by extension."""
    return read_plan_file(path)[0]


def read_plan_file(path: str | Path) -> tuple[list[MissionItem], list[MissionItem] | None]:
    """(mission items, fence items) of a mission file: a .plan's fence is its geoFence ([]
    when it has none: a .plan is the whole plan); a WPL file carries no fence (None)."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise MissionFileError(source, "not a text file (invalid UTF-8)") from None
    if text.lstrip().startswith("{"):
        return parse_plan(text, source), parse_plan_fence(text, source)
    return parse_wpl(text, source), None


def write_mission_file(
    path: str | Path, items: Iterable[MissionItem], cruise_speed_mps: float | None = None,
    fence: Iterable[MissionItem] = (),
) -> None:
    """Write .plan JSON for a `.plan` path (cruise speed and fence as in format_plan), QGC WPL
    110 otherwise (the mission only)."""
    p = Path(path)
    if p.suffix.lower() == ".plan":
        text = format_plan(items, cruise_speed_mps, fence)
    else:
        text = format_wpl(items)
    p.write_text(text, encoding="utf-8")


# --- built-in missions -----------------------------------------------------------------------


def _builtin_files() -> dict[str, Path]:
    root = resources.files("vfo_rt") / "missions"
    return {
        entry.name.removesuffix(".waypoints").lower(): Path(str(entry))
        for entry in root.iterdir()
        if entry.name.endswith(".waypoints")
    }


def _names(files: dict[str, Path]) -> str:
    return ", ".join(sorted(p.stem for p in files.values()))


def builtin_mission(name: str) -> Path:
    """Path of a shipped mission ("simA", "simB"; case-insensitive)."""
    files = _builtin_files()
    key = name.lower().removesuffix(".waypoints")
    if key not in files:
        raise LookupError(f"no built-in mission {name!r}; built-in: {_names(files)}")
    return files[key]


def resolve_mission(name_or_path: str | Path) -> Path:
    """An existing file wins; otherwise a built-in mission name."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    try:
        return builtin_mission(str(name_or_path))
    except LookupError:
        raise FileNotFoundError(
            f"{name_or_path}: no such file and no built-in mission of that name "
            f"(built-in: {_names(_builtin_files())})"
        ) from None
