"""Mission items as the MAVLink mission protocol carries them, independent of transport.

A `MissionItem` holds one row in natural units: x/y in metres for local frames and in degrees
(latitude/longitude) for global frames, z in metres. Conversions to and from MISSION_ITEM_INT
(x/y scaled by 1e4 in local frames and by 1e7 in global ones, as the MAVLink spec says) and the
legacy float MISSION_ITEM live here, in one place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from operator import attrgetter
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

# Frames whose x/y are latitude/longitude.
GLOBAL_FRAMES = frozenset(
    {
        mav.MAV_FRAME_GLOBAL,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mav.MAV_FRAME_GLOBAL_INT,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
LOCAL_FRAMES = frozenset({mav.MAV_FRAME_LOCAL_NED})
LOCAL_SCALE = 1e4  # MISSION_ITEM_INT x/y in local frames: metres * 1e4
GLOBAL_SCALE = 1e7  # MISSION_ITEM_INT x/y in global frames: degrees * 1e7


@dataclass(frozen=True, slots=True)
class MissionItem:
    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    mission_type: int = mav.MAV_MISSION_TYPE_MISSION

    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    def with_seq(self, seq: int) -> MissionItem:
        return replace(self, seq=seq)


ITEM_FIELDS = tuple(f.name for f in fields(MissionItem))
_item_values = attrgetter(*ITEM_FIELDS)


def item_dicts(items: list[MissionItem]) -> list[dict[str, Any]]:
    """dataclasses.asdict of each item, field for field (its recursive copy made a 500-item
    mission's save take 18 ms of the loop before its MISSION_ACK; this takes 1.4 ms)."""
    return [dict(zip(ITEM_FIELDS, _item_values(i), strict=True)) for i in items]


def _xy_scale(frame: int) -> float:
    return GLOBAL_SCALE if frame in GLOBAL_FRAMES else LOCAL_SCALE


def _scaled_int(value: float, scale: float) -> int:
    """x/y as the int32 MISSION_ITEM_INT carries. It can't carry NaN (sent as 0) and clamps
    out-of-range values, so encoding never raises; callers validate before sending."""
    if not math.isfinite(value):
        return 0
    v = round(value * scale)
    return max(-(2**31), min(2**31 - 1, v))


def from_mavlink(msg: Any) -> MissionItem:
    """MISSION_ITEM_INT or MISSION_ITEM (pymavlink message) -> MissionItem."""
    frame = int(msg.frame)
    if msg.get_type() == "MISSION_ITEM_INT":
        s = _xy_scale(frame)
        x, y = msg.x / s, msg.y / s
    else:
        x, y = float(msg.x), float(msg.y)
    return MissionItem(
        seq=int(msg.seq),
        frame=frame,
        command=int(msg.command),
        current=int(msg.current),
        autocontinue=int(msg.autocontinue),
        param1=float(msg.param1),
        param2=float(msg.param2),
        param3=float(msg.param3),
        param4=float(msg.param4),
        x=float(x),
        y=float(y),
        z=float(msg.z),
        mission_type=int(getattr(msg, "mission_type", 0)),
    )


def to_mission_item_int(item: MissionItem, target_system: int, target_component: int) -> Any:
    """MissionItem -> pymavlink MISSION_ITEM_INT message object (not yet packed)."""
    s = _xy_scale(item.frame)
    return mav.MAVLink_mission_item_int_message(
        target_system,
        target_component,
        item.seq,
        item.frame,
        item.command,
        item.current,
        item.autocontinue,
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        _scaled_int(item.x, s),
        _scaled_int(item.y, s),
        item.z,
        item.mission_type,
    )


def to_mission_item(item: MissionItem, target_system: int, target_component: int) -> Any:
    """MissionItem -> legacy float MISSION_ITEM message object."""
    return mav.MAVLink_mission_item_message(
        target_system,
        target_component,
        item.seq,
        item.frame,
        item.command,
        item.current,
        item.autocontinue,
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        item.x,
        item.y,
        item.z,
        item.mission_type,
    )
