"""The paper's Section 6 data, read from ../shared/reference/paper_tables.json (or a copy)."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

from vfo_rt.core.planner import Plan, Waypoint, plan

_CANDIDATES = (
    Path(__file__).resolve().parents[2] / "shared" / "reference" / "paper_tables.json",
    Path(__file__).resolve().parent / "data" / "paper_tables.json",
)


@cache
def tables() -> dict:
    for p in _CANDIDATES:
        if p.is_file():
            return json.loads(p.read_text())
    raise FileNotFoundError("paper_tables.json not found in ../shared/reference or tests/data")


def paper_plan(sim: str) -> Plan:
    d = tables()
    xy = d["waypoints_xy"]
    sgn = d[sim]["sgnU2"]
    par = d["parameters"]
    wps = [Waypoint(x, y, s, par["epsilon"], par["U2"]) for (x, y), s in zip(xy[1:], sgn[1:])]
    return plan(wps, d["final_theta"], par["kp"], par["eta"], start_xy=tuple(xy[0]))


def start_pose() -> tuple[float, float, float]:
    q = tables()["initial_pose"]
    return q["theta"], q["x"], q["y"]


def set_paper_params(gcs: object) -> None:
    """Put a running service in the paper's setting (its profile and final stage, limits off):
    the service's defaults are the practical ones since issue 14."""
    from vfo_rt.mavlink.params import PAPER_PARAMS

    for name, value in PAPER_PARAMS.items():
        gcs.ensure_param(name, float(value))  # type: ignore[attr-defined]
