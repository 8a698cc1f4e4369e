"""`vfo-rt plan` and `vfo-rt simulate`: the method offline, on a mission file."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from vfo_rt.cli.sim_plant import add_plant_options, make_plant
from vfo_rt.core.controller import LIMIT_NAMES, PROFILES
from vfo_rt.core.geo import ned_to_latlon, valid_origin
from vfo_rt.core.planner import VfoInputError
from vfo_rt.core.simulation import simulate
from vfo_rt.core.vfo import ControllerConfig, Limits
from vfo_rt.mavlink.mission_plan import Prepared, prepare_mission, wp_name
from vfo_rt.mavlink.params import PARAM_DEFS, ParamStore, Value
from vfo_rt.mission.files import MissionFileError, read_mission_file, resolve_mission
from vfo_rt.mission.route import (
    CMD_WAYPOINT,
    MAX_DIST_DEFAULT_M,
    Route,
    RouteError,
    RouteSettings,
    build_route,
)

PAPER_MISSIONS = ("sima", "simb")


def _pose(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected THETA,X,Y numbers, got {text!r}") from None
    if len(parts) != 3 or not all(math.isfinite(p) for p in parts):
        raise argparse.ArgumentTypeError(f"expected three finite numbers THETA,X,Y, got {text!r}")
    return parts[0], parts[1], parts[2]


def add_method_options(p: argparse.ArgumentParser) -> None:
    """Options shared by every command that plans or drives a mission offline."""
    g = p.add_argument_group("method")
    g.add_argument("--kp", type=float, default=5.0, help="position gain kp, 1/s (default 5)")
    g.add_argument("--eta", type=float, default=3.5, help="directing gain eta, 0<eta<kp (3.5)")
    g.add_argument("--k1", type=float, default=10.0, help="orientation gain k1, 1/s (10)")
    g.add_argument("--u2", type=float, default=0.4, help="cruise speed U2, m/s (0.4)")
    g.add_argument("--eps", type=float, default=0.1,
                   help="acceptance radius where a way-point's param2 is 0, m (0.1)")
    g.add_argument("--max-dist", type=float, default=MAX_DIST_DEFAULT_M,
                   help="refuse way-points farther than this from home, m, as the service's "
                        f"VFO_MAX_DIST does ({MAX_DIST_DEFAULT_M:g})")
    g.add_argument("--start", type=_pose, default=None, metavar="THETA,X,Y",
                   help="start pose (rad, m, m); default: the home row's position, heading 0")


def _default(name: str) -> float:
    """The service's default of parameter `name`: simulate drives as the service would."""
    return float(next(d.default for d in PARAM_DEFS if d.name == name))


# What --paper (and the built-in simA/simB) means: the paper's setting, limits off.
PAPER_DRIVE = {"rate": 100.0, "profile": "paper", "yaw_tol": 1e-3, "wmax": 0.0, "vmax": 0.0,
               "lag_tau": 0.0, "settle": 0.0, "reverse": True}


def add_drive_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("driving (defaults: the service's parameters; --paper: the paper's)")
    g.add_argument("--paper", action="store_true",
                   help="the paper's setting: 100 Hz, profile paper, yaw tolerance 1e-3, limits "
                        "off, reversing allowed, the paper's final stage (default for simA/simB)")
    g.add_argument("--rate", type=float, default=None,
                   help=f"control rate, Hz (VFO_RATE_HZ, {_default('VFO_RATE_HZ'):g})")
    g.add_argument("--profile", choices=PROFILES, default=None,
                   help="speed profile: paper = eq. (45), decel = deceleration-limited last "
                        "segment (VFO_PROFILE)")
    g.add_argument("--a-dec", type=float, default=_default("VFO_ACCEL_DEC"),
                   help="deceleration of 'decel', m/s^2 (VFO_ACCEL_DEC)")
    g.add_argument("--lag-tau", type=float, default=None,
                   help=f"vehicle response lag, s (VFO_LAG_TAU, {_default('VFO_LAG_TAU'):g})")
    g.add_argument("--settle", type=float, default=None,
                   help="at rest in tolerance this long completes, s; 0 = the paper's final "
                        f"stage (VFO_SETTLE_T, {_default('VFO_SETTLE_T'):g})")
    g.add_argument("--reverse", type=int, choices=(0, 1), default=None,
                   help="1: may back up inside a forward segment (VFO_REVERSE)")
    g.add_argument("--yaw-tol", type=float, default=None,
                   help=f"final orientation tolerance, rad (VFO_YAW_TOL, {_default('VFO_YAW_TOL'):g})")
    g.add_argument("--wmax", type=float, default=None,
                   help=f"yaw-rate limit, rad/s, 0 = off (VFO_WMAX, {_default('VFO_WMAX'):g})")
    g.add_argument("--vmax", type=float, default=None,
                   help=f"speed limit, m/s, 0 = off (VFO_VMAX, {_default('VFO_VMAX'):g})")
    g.add_argument("--track-width", type=float, default=_default("VFO_TRACK_W"),
                   help="track width of the wheel-speed limit, m, 0 = off (VFO_TRACK_W)")
    g.add_argument("--wheel-max", type=float, default=_default("VFO_WHEEL_MAX"),
                   help="max wheel rim speed, m/s, 0 = off (VFO_WHEEL_MAX)")
    g.add_argument("--t-max", type=float, default=600.0, help="give up after this long, s (600)")
    add_plant_options(p)


def drive_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The driving options resolved: given > paper (--paper, simA/simB) > service defaults."""
    paper = args.paper or Path(str(args.mission)).stem.lower() in PAPER_MISSIONS
    service = {"rate": _default("VFO_RATE_HZ"),
               "profile": "paper" if _default("VFO_PROFILE") == 0 else "decel",
               "yaw_tol": _default("VFO_YAW_TOL"), "wmax": _default("VFO_WMAX"),
               "vmax": _default("VFO_VMAX"), "lag_tau": _default("VFO_LAG_TAU"),
               "settle": _default("VFO_SETTLE_T"), "reverse": _default("VFO_REVERSE") == 1}
    base = PAPER_DRIVE if paper else service
    out = {k: (getattr(args, k) if getattr(args, k) is not None else v) for k, v in base.items()}
    out["reverse"] = bool(out["reverse"])
    return out


def add_axes_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--axes", choices=("auto", "paper", "north-up"), default="auto",
                   help="path plot axes: paper = x (north) to the right, y (east) up, as the "
                        "paper draws its figures; north-up = a map, east to the right; auto "
                        "(default) = north-up for a mission in a global frame, else paper")


def north_up(axes: str, route: Route) -> bool:
    """Draw north-up? For --axes auto: when the mission's way-points are latitude/longitude."""
    if axes != "auto":
        return axes == "north-up"
    return any(it.is_global and it.command == CMD_WAYPOINT for it in route.items[1:])


def load_route(args: argparse.Namespace) -> tuple[Route, tuple[float, float, float]]:
    """Mission file -> planned route and start pose. Raises the file or route error."""
    path = resolve_mission(args.mission)
    items = read_mission_file(path)
    start = args.start
    if start is None:
        home = items[0] if items else None
        start = (0.0, home.x, home.y) if home is not None and not home.is_global else (0.0, 0.0, 0.0)
    settings = RouteSettings(kp=args.kp, eta=args.eta, u2_mps=args.u2, eps_m=args.eps,
                             max_dist_m=args.max_dist)
    route = build_route(items, settings, start_xy=(start[1], start[2]))
    if route.plan is None:
        raise RouteError(None, 0, "the mission has no way-points")
    return route, start


def _fail(msg: str) -> int:
    print(f"vfo-rt: {msg}", file=sys.stderr)
    return 2


def _fail_load(args: argparse.Namespace, exc: Exception) -> int:
    # A mission refusal in the words the service and `vfo-rt mission upload` use.
    if isinstance(exc, RouteError):
        return _fail(f"{args.mission}: {exc.refusal}")
    return _fail(str(exc))


def _origin(text: str) -> tuple[float, float]:
    try:
        lat, lon = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON, got {text!r}") from None
    if not valid_origin(lat, lon):
        raise argparse.ArgumentTypeError(f"not a usable latitude, longitude: {text!r}")
    return lat, lon


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}") from None


def plan_values(args: argparse.Namespace) -> dict[str, Value]:
    """The service's parameter defaults, with the method options and --param on top: what
    the service would plan the mission with."""
    store = ParamStore()
    for name, v in (("VFO_KP", args.kp), ("VFO_ETA", args.eta), ("WP_SPEED", args.u2),
                    ("WP_RADIUS", args.eps), ("VFO_MAX_DIST", args.max_dist),
                    ("VFO_CORRIDOR", args.corridor), ("VFO_AUTO_ETA", int(args.auto_eta)),
                    *args.param):
        ok, why = store.check(name, v)
        if not ok:
            raise ValueError(f"{name}: {why}")
        store.set(name, v)
    return store.snapshot()


def _prediction_json(prep: Prepared) -> dict[str, Any] | None:
    pr = prep.prediction
    return None if pr is None else {**asdict(pr), "length_ratio": pr.length_ratio}


def geojson(prep: Prepared, origin: tuple[float, float]) -> dict[str, Any]:
    """The predicted path as a LineString and the way-points as Points, in lon/lat."""
    pr, p = prep.prediction, prep.route.plan
    assert pr is not None and p is not None

    def lonlat(x: float, y: float) -> list[float]:
        lat, lon = ned_to_latlon(x, y, origin[0], origin[1])
        return [round(lon, 8), round(lat, 8)]

    feats: list[dict[str, Any]] = [{
        "type": "Feature", "properties": {"name": "predicted path",
                                          "duration_s": pr.duration_s,
                                          "max_dev_m": pr.max_dev_m},
        "geometry": {"type": "LineString",
                     "coordinates": [lonlat(x, y) for x, y in zip(pr.path_x_m, pr.path_y_m)]}}]
    for i, w in enumerate(p.waypoints, start=1):
        feats.append({"type": "Feature", "properties": {"name": f"WP{w.seq}", "index": i},
                      "geometry": {"type": "Point", "coordinates": lonlat(w.x_m, w.y_m)}})
    return {"type": "FeatureCollection", "features": feats}


def cmd_plan(args: argparse.Namespace) -> int:
    try:
        path = resolve_mission(args.mission)
        items = read_mission_file(path)
        values = plan_values(args)
        origin = args.origin
        home = items[0] if items else None
        is_global = any(it.is_global for it in items[1:])
        if args.geojson and not is_global and origin is None:
            return _fail("--geojson: a local-frame mission needs --origin LAT,LON")
        if origin is None and home is not None and home.is_global and is_global:
            origin = (home.x, home.y)  # as build_route does: home stands in for the origin
        prep = prepare_mission(items, values, origin, args.start)
        if prep.route.plan is None:
            raise RouteError(None, 0, "the mission has no way-points")
    except (OSError, MissionFileError, RouteError, VfoInputError, ValueError) as exc:
        return _fail_load(args, exc)
    route, p, pr = prep.route, prep.route.plan, prep.prediction
    rows = []
    for i, (w, th, t_hat) in enumerate(zip(p.waypoints, p.theta_rad, p.t_hat_s, strict=True), 1):
        rows.append({
            "index": i, "seq": w.seq, "x_m": w.x_m, "y_m": w.y_m, "theta_rad": th,
            "planned": i < p.n, "direction": "forward" if w.sgn > 0 else "backward",
            "eps_m": w.eps_m, "u2_mps": w.u2_mps, "t_hat_s": t_hat, "eta": p.eta_of(i),
        })  # fmt: skip
    if args.json:
        print(json.dumps({"waypoints": rows, "predicted_duration_s": p.predicted_duration_s,
                          "kp": p.kp, "eta": p.eta, "start_pose": prep.start_pose,
                          "prediction": _prediction_json(prep), "notes": list(prep.notes)},
                         indent=2))
    else:
        print(f"{'wp':>3} {'seq':>4} {'x_m':>9} {'y_m':>9} {'theta_rad':>10}  {'kind':8} "
              f"{'dir':>8} {'eta':>6} {'T_hat_s':>8}")
        for r in rows:
            t_hat = "-" if r["t_hat_s"] is None else f"{r['t_hat_s']:.1f}"
            kind = "planned" if r["planned"] else "given"
            print(f"{r['index']:>3} {r['seq']:>4} {r['x_m']:>9.3f} {r['y_m']:>9.3f} "
                  f"{r['theta_rad']:>10.3f}  {kind:8} {r['direction']:>8} {r['eta']:>6.3g} "
                  f"{t_hat:>8}")
        d = p.predicted_duration_s
        print(f"bound (44), gamma=0: {'-' if d is None else f'{d:.1f} s'}")
        if pr is not None:
            x, y = pr.max_dev_xy_m
            print(f"predicted ({prep.rate_hz:g} Hz, from {prep.start_pose[1]:.2f}, "
                  f"{prep.start_pose[2]:.2f}): {pr.duration_s:.1f} s, "
                  f"{'complete' if pr.complete else 'NOT complete'}, every way-point "
                  f"{'passed' if pr.all_within_eps else 'NOT passed'}")
            print(f"path {pr.path_length_m:.2f} m against {pr.polyline_length_m:.2f} m of "
                  f"straight segments ({100 * (pr.length_ratio - 1):+.1f} %)")
            print(f"largest distance from the segments {pr.max_dev_m:.3f} m at ({x:.2f}, "
                  f"{y:.2f}), t {pr.max_dev_t_s:.1f} s, toward "
                  f"{wp_name(route, pr.max_dev_segment)}")
            print(f"largest |u1| {pr.max_abs_u1_radps:.2f} rad/s, |u2| {pr.max_abs_u2_mps:.2f} "
                  f"m/s; final errors {pr.final_position_error_m:.4f} m, "
                  f"{pr.final_orientation_error_rad:.2e} rad")
        for note in prep.notes:
            print(note)
    if args.geojson:
        assert origin is not None
        Path(args.geojson).write_text(json.dumps(geojson(prep, origin)))
        print(f"wrote {args.geojson}", file=sys.stderr)
    if getattr(args, "plot", None):
        from vfo_rt.cli.plots import plot_plan

        plot_plan(p, args.plot, north_up=north_up(args.axes, route),
                  predicted_xy=None if pr is None else (pr.path_x_m, pr.path_y_m),
                  corridor_m=float(values["VFO_CORRIDOR"]))
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    try:
        route, start = load_route(args)
        d = drive_settings(args)
        cfg = ControllerConfig(
            k1=args.k1,
            profile=d["profile"],
            a_dec_mps2=args.a_dec,
            yaw_tol_rad=d["yaw_tol"],
            limits=Limits(d["wmax"], d["vmax"], args.track_width, args.wheel_max),
            lag_tau_s=d["lag_tau"], allow_reverse=d["reverse"], settle_s=d["settle"],
            settle_speed_mps=_default("VFO_SETTLE_V"), settle_rate_radps=_default("VFO_SETTLE_W"),
        )
        plant, sensor = make_plant(args, start)
    except (OSError, MissionFileError, RouteError, VfoInputError, ValueError) as exc:
        return _fail_load(args, exc)
    rate = d["rate"]
    if not (math.isfinite(rate) and 1.0 <= rate <= 10000.0):
        return _fail(f"--rate must be in [1, 10000] Hz, got {rate}")
    p = route.plan
    assert p is not None
    res = simulate(p, cfg, start_pose=start, rate_hz=rate, t_max_s=args.t_max,
                   record=bool(getattr(args, "plot", None)), plant=plant, sensor=sensor)
    out = {
        "profile": cfg.profile,
        "rate_hz": rate,
        "waypoints": [{"index": i, "seq": seq, "passed_s": t} for i, seq, t in res.passed],
        "complete": res.complete,
        "mission_time_s": res.mission_time_s,
        "end_time_s": res.end_time_s,
        "final_pose": {"theta_rad": res.final_pose[0], "x_m": res.final_pose[1],
                       "y_m": res.final_pose[2]},
        "final_position_error_m": res.final_position_error_m,
        "final_orientation_error_rad": res.final_orientation_error_rad,
        "max_abs_u1_radps": res.max_abs_u1_radps,
        "max_abs_u2_mps": res.max_abs_u2_mps,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"profile {cfg.profile}, {rate:g} Hz, limits "
              f"{'off' if cfg.limits == Limits() else cfg.limits}")
        print(f"{'wp':>3} {'seq':>4} {'passed_s':>9}")
        for w in out["waypoints"]:
            print(f"{w['index']:>3} {w['seq']:>4} {w['passed_s']:>9.2f}")
        print(f"mission time (last way-point passed): {res.mission_time_s:.2f} s; "
              f"complete at {res.end_time_s:.2f} s")
        print(f"final pose: theta {res.final_pose[0]:.4f} rad, x {res.final_pose[1]:.4f} m, "
              f"y {res.final_pose[2]:.4f} m")
        print(f"final errors: position {res.final_position_error_m:.4f} m, orientation "
              f"{res.final_orientation_error_rad:.2e} rad; max |u1| "
              f"{res.max_abs_u1_radps:.2f} rad/s")
        if not res.complete:
            print(f"mission NOT complete within {args.t_max:g} s")
    if getattr(args, "plot", None):
        from vfo_rt.cli.plots import plot_run

        plot_run(p, res.trace, args.plot, limit_names=LIMIT_NAMES,
                 north_up=north_up(args.axes, route))
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0 if res.complete else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan a mission's way-point orientations (S0-S7)",
                       description="Plan the way-point orientations of a mission: a QGC WPL "
                                   "110 or QGroundControl .plan file (local NED or global "
                                   "frames; global way-points about the home row), or a "
                                   "built-in: simA, simB. The mission is checked as the "
                                   "service checks an upload.")
    p.add_argument("mission", help="mission file (.waypoints or .plan), or simA / simB")
    add_method_options(p)
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plot", metavar="PNG", help="also draw the plan, the predicted path and "
                   "the corridor (needs matplotlib)")
    p.add_argument("--corridor", type=float, default=0.0, metavar="M",
                   help="keep the predicted path this close to the segments, m (VFO_CORRIDOR)")
    p.add_argument("--auto-eta", action="store_true",
                   help="choose eta per segment from predicted paths (VFO_AUTO_ETA 1)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="any service parameter, e.g. VFO_WMAX=2 (repeatable)")
    p.add_argument("--geojson", metavar="OUT", help="write the predicted path and way-points "
                   "as GeoJSON (lon/lat; a local mission needs --origin)")
    p.add_argument("--origin", type=_origin, default=None, metavar="LAT,LON",
                   help="latitude/longitude of the local origin (global missions: home)")
    add_axes_option(p)
    p.set_defaults(func=cmd_plan)

    s = sub.add_parser("simulate", help="drive a mission offline (no MAVLink)",
                       description="Closed loop of the discrete controller and an exact "
                                   "unicycle, no MAVLink. Exit 0 when the mission completes.")
    s.add_argument("mission", help="mission file (.waypoints or .plan), or simA / simB")
    add_method_options(s)
    add_drive_options(s)
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--plot", metavar="PNG", help="draw path and time plots (needs matplotlib)")
    add_axes_option(s)
    s.set_defaults(func=cmd_simulate)
