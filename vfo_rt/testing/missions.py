"""Comparing missions as a vehicle stores them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from vfo_rt.mission.items import GLOBAL_FRAMES, MissionItem


def _f32(v: float) -> float:
    return float(np.float32(v))


def same_mission(a: Sequence[MissionItem], b: Sequence[MissionItem]) -> bool:
    """Equal as the vehicle stores them: params compared as float32, x/y on the
    MISSION_ITEM_INT grid of their frame; `current` (the vehicle's marker) ignored."""
    if len(a) != len(b):
        return False
    for p, q in zip(a, b):
        if (p.seq, p.frame, p.command, p.autocontinue) != (q.seq, q.frame, q.command,
                                                           q.autocontinue):
            return False
        for f in ("param1", "param2", "param3", "param4", "z"):
            u, v = _f32(getattr(p, f)), _f32(getattr(q, f))
            if not (u == v or (math.isnan(u) and math.isnan(v))):
                return False
        scale = 1e7 if p.frame in GLOBAL_FRAMES else 1e4
        for f in ("x", "y"):
            if round(getattr(p, f) * scale) != round(getattr(q, f) * scale):
                return False
    return True
