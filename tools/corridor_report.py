"""Corridor report (issue 15): the mission set with VFO_CORRIDOR and VFO_WMAX 2, default eta
against VFO_AUTO_ETA 1: predicted and driven largest distance from the polyline, way-points
within eps, time against the corridor-off run, path length auto-eta against default eta.

    python3 -m tools.corridor_report                    # 24 missions, ideal plant, driven
    python3 -m tools.corridor_report --plant diffdrive  # a lagging differential drive
    python3 -m tools.corridor_report --no-drive         # predictions only (seconds)

Driven = lockstep through real vfo-sim and vfo-rt processes, measured on the simulator's true
trajectory (`vfo-sim --log-trajectory`). One mission at a time (a report, not a benchmark).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

from tools.arrival import _closest
from vfo_rt.core.prediction import point_distances
from vfo_rt.mavlink import modes
from vfo_rt.mavlink.mission_plan import prepare_mission
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mission.items import MissionItem
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim
from vfo_rt.testing.mission_set import mission_set

WP = mav.MAV_CMD_NAV_WAYPOINT
PLANT_ARGS = {"ideal": ("--plant", "ideal"),
              "diffdrive": ("--plant", "diffdrive", "--track-width", "0.3", "--wheel-radius",
                            "0.05", "--wheel-max", "20", "--wheel-tau", "0.05",
                            "--accel-max", "100")}
PLANT_PARAMS = {"ideal": {"VFO_LAG_TAU": 0.0},
                "diffdrive": {"VFO_LAG_TAU": 0.05, "VFO_TRACK_W": 0.3, "VFO_WHEEL_MAX": 1.0}}
VARIANTS = ("off", "corridor", "auto")


def values(plant: str, variant: str, corridor_m: float) -> dict[str, float]:
    v = {k: float(x) for k, x in ParamStore().snapshot().items()}
    v.update(PLANT_PARAMS[plant])
    v["VFO_WMAX"] = 2.0
    v["VFO_CORRIDOR"] = 0.0 if variant == "off" else corridor_m
    v["VFO_AUTO_ETA"] = 1.0 if variant == "auto" else 0.0
    return v


def drive(items: list[MissionItem], vals: dict[str, float], plant: str, workdir: Path,
          timeout_s: float = 300.0) -> tuple[list[tuple[float, ...]], float]:
    """Lockstep run: the true trajectory rows (t, theta, x, y, ...) and the time to
    "Mission complete" (vehicle time; nan if it did not come)."""
    traj_f = workdir / "traj.csv"
    home = items[0]
    with Harness() as h:
        _sim, port = start_sim(h, "--lockstep", "--hold-idle", f"--start=0,{home.x},{home.y}",
                              "--log-trajectory", str(traj_f), *PLANT_ARGS[plant])
        _svc, gport = start_service(h, port, "--clock", "vehicle", "--no-state")
        gcs = GroundStation(gport, harness=h)
        try:
            gcs.wait_heartbeat()
            gcs.ensure_params(vals)
            gcs.upload(items)
            gcs.set_mode(modes.AUTO)
            gcs.arm()
            done = gcs.wait_text(r"Mission complete", timeout=timeout_s)
            msg = gcs.recv(["LOCAL_POSITION_NED"], timeout=5.0)
            t_end = msg.time_boot_ms * 1e-3 if msg is not None else math.nan
        finally:
            gcs.close()
    with open(traj_f) as f:
        rows = [tuple(float(v) for v in r) for r in csv.reader(f) if r and r[0][0] != "t"]
    return rows, arrival_time(rows) if done and t_end == t_end else math.nan


def arrival_time(rows: list[tuple[float, ...]], pos_m: float = 0.002, yaw_rad: float = 0.005
                 ) -> float:
    """From the first commanded motion to the last time the true pose was away from where it
    came to rest (position pos_m, yaw yaw_rad): vehicle time, whatever the wall clock did."""
    moving = next((r[0] for r in rows if abs(r[5]) > 0.0 or abs(r[4]) > 0.0), math.nan)
    _t, th, x, y = rows[-1][:4]
    away = [r[0] for r in rows
            if math.hypot(r[2] - x, r[3] - y) > pos_m or abs(r[1] - th) > yaw_rad]
    return (away[-1] if away else rows[-1][0]) - moving


def driven_metrics(rows: list[tuple[float, ...]], items: list[MissionItem]
                   ) -> tuple[float, bool]:
    """(largest distance of the true path from the polyline, every way-point within eps in
    order)."""
    radius = ParamStore().get("WP_RADIUS")
    pts = [(it.x, it.y, it.param2 or radius) for it in items[1:] if it.command == WP]
    px = [items[0].x] + [p[0] for p in pts]
    py = [items[0].y] + [p[1] for p in pts]
    dev = float(point_distances([r[2] for r in rows], [r[3] for r in rows], px, py).max())
    i, ok = 0, True
    for x, y, eps in pts:
        d, i = _closest(rows, x, y, i)
        ok = ok and d <= eps + 1e-9
    return dev, ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plant", choices=sorted(PLANT_ARGS), default="ideal")
    ap.add_argument("--corridor", type=float, default=0.25)
    ap.add_argument("--no-drive", action="store_true", help="predictions only")
    ap.add_argument("--missions", default="", help="comma-separated names (default: all 24)")
    a = ap.parse_args(argv)
    ms = mission_set()
    if a.missions:
        ms = {k: v for k, v in ms.items() if k in a.missions.split(",")}
    print(f"plant {a.plant}, VFO_CORRIDOR {a.corridor:g} m, VFO_WMAX 2 rad/s; dev = largest "
          "distance from the polyline (m), pred / driven")
    head = (f"{'mission':10} {'off dev':>8} {'cor dev p/d':>12} {'auto dev p/d':>13} "
            f"{'WP eps c/a':>10} {'t cor/off':>9} {'t auto/off':>10} {'len auto/def':>12}")
    print(head)
    rows_out = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, items in ms.items():
            r: dict[str, float | bool] = {}
            for var in VARIANTS:
                vals = values(a.plant, var, a.corridor)
                try:
                    prep = prepare_mission(items, vals, None, None)
                except ValueError as exc:
                    print(f"{name}: {var} refused: {exc}", file=sys.stderr)
                    r[f"{var}_refused"] = True
                    continue
                pr = prep.prediction
                assert pr is not None
                r[f"{var}_pdev"], r[f"{var}_plen"] = pr.max_dev_m, pr.path_length_m
                r[f"{var}_pt"] = pr.duration_s
                if not a.no_drive:
                    traj, t = drive(items, vals, a.plant, Path(tmp))
                    dev, ok = driven_metrics(traj, items)
                    r[f"{var}_ddev"], r[f"{var}_dt"], r[f"{var}_ok"] = dev, t, ok
            key_t = "dt" if not a.no_drive else "pt"
            g = lambda k, r=r: float(r.get(k, math.nan))  # noqa: E731
            line = (f"{name:10} {g('off_pdev'):8.3f} {g('corridor_pdev'):5.3f}/"
                    f"{g('corridor_ddev'):6.3f} {g('auto_pdev'):6.3f}/{g('auto_ddev'):6.3f} "
                    f"{str(r.get('corridor_ok', '-'))[0] + '/' + str(r.get('auto_ok', '-'))[0]:>10} "
                    f"{g('corridor_' + key_t) / g('off_' + key_t):9.3f} "
                    f"{g('auto_' + key_t) / g('off_' + key_t):10.3f} "
                    f"{g('auto_plen') / g('corridor_plen'):12.3f}")
            print(line, flush=True)
            rows_out.append((r, key_t))
    print("summary:")
    for var in ("corridor", "auto"):
        for kind in ("pdev", "ddev"):
            vs = [float(r[f"{var}_{kind}"]) for r, _ in rows_out if f"{var}_{kind}" in r]
            if vs:
                inside = sum(v <= a.corridor for v in vs)
                print(f"  {var:8} {'predicted' if kind == 'pdev' else 'driven':9} dev: worst "
                      f"{max(vs):.3f} m, mean {sum(vs) / len(vs):.3f} m, inside "
                      f"{inside}/{len(vs)}")
        oks = [bool(r[f"{var}_ok"]) for r, _ in rows_out if f"{var}_ok" in r]
        if oks:
            print(f"  {var:8} every WP within eps (driven): {sum(oks)}/{len(oks)}")
        ts = [float(r[f"{var}_{k}"]) / float(r[f"off_{k}"]) for r, k in rows_out
              if f"{var}_{k}" in r and f"off_{k}" in r]
        if ts:
            print(f"  {var:8} time / corridor-off: worst {max(ts):.3f}, mean "
                  f"{sum(ts) / len(ts):.3f}")
    ls = [float(r["auto_plen"]) / float(r["corridor_plen"]) for r, _ in rows_out
          if "auto_plen" in r and "corridor_plen" in r]
    ls_off = [float(r["auto_plen"]) / float(r["off_plen"]) for r, _ in rows_out
              if "auto_plen" in r and "off_plen" in r]
    if ls:
        print(f"  path length auto-eta / default-eta (both with the corridor): mean "
              f"{sum(ls) / len(ls):.3f}, worst {max(ls):.3f}")
        print(f"  path length auto-eta / default-eta corridor off: mean "
              f"{sum(ls_off) / len(ls_off):.3f}, worst {max(ls_off):.3f}")
    print(f"[{time.perf_counter() - t_start:.0f} s]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
