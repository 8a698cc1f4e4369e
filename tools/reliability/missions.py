"""Missions for the reliability scenarios: SimA, random valid missions, and a bounded download.
"""

from __future__ import annotations

import math
import random
from dataclasses import replace
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli.mission_client import (
    MissionTransferError,
    download,
)
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import MissionItem


# ---- missions -------------------------------------------------------------------------------
def sima() -> list[MissionItem]:
    return read_mission_file(builtin_mission("simA"))


def _on_grid(v: float) -> float:
    # Local-frame x/y travel as int32 metres * 1e4 in MISSION_ITEM_INT.
    return round(v * 1e4) / 1e4


def random_mission(rng: random.Random, n_items: int) -> list[MissionItem]:
    """A valid mission of n_items rows (home + way-points, some speed/reverse changes)."""
    if n_items < 2:
        raise ValueError("a mission needs home and one way-point")
    frame = mav.MAV_FRAME_LOCAL_NED
    home = MissionItem(0, frame, mav.MAV_CMD_NAV_WAYPOINT, x=-4.0, y=3.5)
    rows = [home]
    x, y = _on_grid(rng.uniform(-10, 10)), _on_grid(rng.uniform(-10, 10))
    heading = rng.uniform(-math.pi, math.pi)
    while len(rows) < n_items:
        seq = len(rows)
        last = seq == n_items - 1
        r = rng.random()
        if not last and r < 0.08:
            speed = round(rng.uniform(0.2, 1.0), 3)
            rows.append(
                MissionItem(
                    seq,
                    mav.MAV_FRAME_MISSION,
                    mav.MAV_CMD_DO_CHANGE_SPEED,
                    param1=1.0,
                    param2=speed,
                    param3=-1.0,
                )
            )
            continue
        if not last and r < 0.12:
            rows.append(
                MissionItem(
                    seq,
                    mav.MAV_FRAME_MISSION,
                    mav.MAV_CMD_DO_SET_REVERSE,
                    param1=float(rng.randint(0, 1)),
                )
            )
            continue
        heading += rng.uniform(-2.0, 2.0)
        step = rng.uniform(0.5, 4.0)
        x, y = _on_grid(x + step * math.cos(heading)), _on_grid(y + step * math.sin(heading))
        radius = 0.0 if rng.random() < 0.3 else round(rng.uniform(0.005, 0.5), 4)
        yaw = (
            (math.nan if rng.random() < 0.3 else round(rng.uniform(-180, 180), 3)) if last else 0.0
        )
        rows.append(
            MissionItem(seq, frame, mav.MAV_CMD_NAV_WAYPOINT, param2=radius, param4=yaw, x=x, y=y)
        )
    return rows


def shifted_sima(rng: random.Random) -> list[MissionItem]:
    dx, dy = _on_grid(rng.uniform(-5, 5)), _on_grid(rng.uniform(-5, 5))
    return [replace(it, x=_on_grid(it.x + dx), y=_on_grid(it.y + dy)) for it in sima()]


def _download(conn: Any, tries: int = 3) -> list[MissionItem] | None:
    for _ in range(tries):
        try:
            return download(conn)
        except MissionTransferError:
            continue
    return None


