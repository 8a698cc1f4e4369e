"""The one pipeline from mission items and parameter values to what is driven: the route
(`build_route` with `route_settings`), the gain choice and corridor shaping (VFO_AUTO_ETA,
VFO_CORRIDOR) and the predicted path. The service (upload, re-plan, restore), `vfo-rt plan`
and `vfo-rt evaluate` all plan through `prepare_mission`, so they agree.

The prediction's plant is what the parameters say of the vehicle, since the service knows no
more: the control rate VFO_RATE_HZ and, when VFO_LAG_TAU > 0, a first-order lag of that time
constant on the yaw rate and speed (`prediction.LagPlant`); else the ideal unicycle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.corridor import CorridorError, shape
from vfo_rt.core.geo import latlon_to_ned
from vfo_rt.core.plant import Plant
from vfo_rt.core.prediction import Prediction
from vfo_rt.core.vfo import ControllerConfig
from vfo_rt.mavlink.params import Value, controller_config, route_settings
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import Route, RouteError, build_route


@dataclass(frozen=True)
class Prepared:
    route: Route  # its plan is the one to drive (shaped when the corridor or auto-eta is on)
    config: ControllerConfig
    rate_hz: float
    start_pose: tuple[float, float, float]  # theta, x, y the prediction started from
    prediction: Prediction | None  # None: an empty mission, or not predicted (predict=False)
    notes: tuple[str, ...]  # what the shaping did, for the operator
    segment: int = 1  # the way-point (1..N) the prediction starts toward (start_segment)


def default_start(items: Sequence[MissionItem], origin_latlon: tuple[float, float] | None
                  ) -> tuple[float, float, float] | None:
    """Where a mission starts when the vehicle's pose is unknown: the home row (local, or
    global about a known origin), heading 0; None when that is not known either."""
    if not items:
        return None
    home = items[0]
    if not (math.isfinite(home.x) and math.isfinite(home.y)):
        return None
    if not home.is_global:
        return 0.0, float(home.x), float(home.y)
    if origin_latlon is not None:
        x, y = latlon_to_ned(home.x, home.y, origin_latlon[0], origin_latlon[1])
        return 0.0, x, y
    return 0.0, 0.0, 0.0  # a global home with no origin is the origin itself


def start_segment(route: Route, current_seq: int | None) -> int:
    """The way-point (1..N) driving goes on toward when the mission replaces one under way at
    item `current_seq` (as the service does: the first way-point at or after it, else the
    last); 1 when not under way."""
    if current_seq is None or route.plan is None:
        return 1
    return route.segment_of_seq(max(current_seq, 1)) or route.plan.n


def wp_name(route: Route, segment: int) -> str:
    """`WP3`: the mission item (seq) that ends plan segment `segment`."""
    assert route.plan is not None
    return f"WP{route.plan.waypoints[segment - 1].seq}"


def prepare_mission(
    items: Sequence[MissionItem],
    values: Mapping[str, Value],
    origin_latlon: tuple[float, float] | None,
    start_pose: tuple[float, float, float] | None,
    plant: Plant | None = None,
    predict: bool = True,
    current_seq: int | None = None,
) -> Prepared:
    """Plan, shape and predict. start_pose None: `default_start` (else the first way-point).
    plant: the prediction's plant (default: the parameters' model). predict False: no
    prediction unless the shaping needs one (`vfo-rt evaluate` drives the plan itself).
    current_seq: under way, the item driving goes on toward (the service keeps its current
    item across an upload): the prediction starts from start_pose toward it, not way-point 1.
    Raises RouteError with the reason named: the items' (as build_route) or the corridor's."""
    config = controller_config(values)
    rate_hz = float(values["VFO_RATE_HZ"])
    start = start_pose or default_start(items, origin_latlon)
    route = build_route(items, route_settings(values), origin_latlon,
                        None if start is None else (start[1], start[2]))
    if route.plan is None:
        return Prepared(route, config, rate_hz, start or (0.0, 0.0, 0.0), None, ())
    p = route.plan
    if start is None:  # no home either: from way-point 1, facing way-point 2
        w = p.waypoints
        th = math.atan2(w[1].y_m - w[0].y_m, w[1].x_m - w[0].x_m) if p.n > 1 else p.theta_rad[0]
        start = (th, w[0].x_m, w[0].y_m)
    corridor_m = float(values.get("VFO_CORRIDOR", 0.0))
    auto = int(values.get("VFO_AUTO_ETA", 0)) == 1
    segment = start_segment(route, current_seq)
    if not predict and corridor_m <= 0.0 and not auto:
        return Prepared(route, config, rate_hz, start, None, (), segment)
    try:
        shaped = shape(p, config, start, rate_hz, corridor_m, auto, plant, segment)
    except CorridorError as exc:
        pr = exc.prediction
        if exc.unchecked:
            raise RouteError(None, mav.MAV_MISSION_DENIED,
                             f"corridor {corridor_m:g} m cannot be checked: the predicted run "
                             f"does not complete within {pr.duration_s:.0f} s") from exc
        x, y = pr.max_dev_xy_m
        raise RouteError(None, mav.MAV_MISSION_DENIED,
                         f"corridor {corridor_m:g} m cannot be kept: predicted {pr.max_dev_m:.2f} "
                         f"m off near {wp_name(route, pr.max_dev_segment)} ({x:.2f}, {y:.2f})"
                         ) from exc
    route = replace(route, plan=shaped.plan)
    return Prepared(route, config, rate_hz, start, shaped.prediction,
                    eta_notes(route, corridor_m, auto), segment)


def predict_prepared(prep: Prepared, plant: Plant | None = None) -> Prepared:
    """`prep` with its predicted path, for a plan prepared with predict=False (and so not
    shaped): the same route, predicted as prepare_mission would have predicted it."""
    p = prep.route.plan
    if p is None or prep.prediction is not None:
        return prep
    shaped = shape(p, prep.config, prep.start_pose, prep.rate_hz, 0.0, False, plant,
                   prep.segment)
    return replace(prep, prediction=shaped.prediction)


def eta_notes(route: Route, corridor_m: float, auto: bool) -> tuple[str, ...]:
    """What the shaping chose, short enough for a STATUSTEXT."""
    p = route.plan
    if p is None or p.etas is None:
        return ()
    why = "auto" if auto else f"corridor {corridor_m:g} m"
    etas = sorted(p.etas)
    if etas[0] == etas[-1]:
        return (f"eta {etas[0]:.2g} ({why})",)
    return (f"eta {etas[0]:.2g}..{etas[-1]:.2g} per WP ({why})",)


def prediction_texts(prep: Prepared) -> list[str]:
    """The upload report: `Mission: 5 WP, predicted 39.1 s, path 7.42 m +12%` and
    `max 0.31 m off at WP3, |w|<=1.9 rad/s`, each within a STATUSTEXT (50 chars)."""
    route, pr = prep.route, prep.prediction
    n = route.n_waypoints
    if pr is None:
        return [f"Mission: {n} WP"]
    path = f"path {pr.path_length_m:.2f} m {100.0 * (pr.length_ratio - 1.0):+.0f}%"
    first = f"Mission: {n} WP, predicted {pr.duration_s:.1f} s, {path}"
    if len(first) > 50:
        first = f"Mission: {n} WP, {pr.duration_s:.1f} s, {path}"
    second = (f"max {pr.max_dev_m:.2f} m off at {wp_name(route, pr.max_dev_segment)}, "
              f"|w|<={pr.max_abs_u1_radps:.1f} rad/s")
    texts = [first]
    texts.append(second)
    if not pr.complete or not pr.all_within_eps:
        texts.append("Warning: predicted run does not complete")
    return texts + list(prep.notes)
