"""Mission items + parameter values -> what is driven, for `vfo-rt evaluate`.

# replaced by vfo_rt.mavlink.mission_plan at the merge
A stand-in with the signature of the service's one pipeline (`prepare_mission`): the route
as the service plans an upload (`Pilot._route_settings`) and the controller configuration
from the same values (`controller_config`). It predicts nothing itself (prediction=None).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from vfo_rt.core.vfo import ControllerConfig
from vfo_rt.mavlink.params import Value, controller_config
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import Route, RouteError, RouteSettings, build_route


@dataclass(frozen=True)
class Prepared:
    route: Route
    config: ControllerConfig
    rate_hz: float
    start_pose: tuple[float, float, float]
    prediction: object | None
    notes: tuple[str, ...]


def prepare_mission(
    items: Sequence[MissionItem],
    values: Mapping[str, Value],
    origin_latlon: tuple[float, float] | None,
    start_pose: tuple[float, float, float],
) -> Prepared:
    """Raises RouteError (the refusal, reason named) as the service refuses an upload."""
    settings = RouteSettings(kp=float(values["VFO_KP"]), eta=float(values["VFO_ETA"]),
                             u2_mps=float(values["WP_SPEED"]), eps_m=float(values["WP_RADIUS"]),
                             max_dist_m=float(values["VFO_MAX_DIST"]))
    route = build_route(items, settings, origin_latlon, (start_pose[1], start_pose[2]))
    if route.plan is None:
        raise RouteError(None, 0, "the mission has no way-points")
    return Prepared(route, controller_config(values), float(values["VFO_RATE_HZ"]), start_pose,
                    None, ())
