"""Arrival report (issue 14): missions over MAVLink in lockstep on four plants, measured from
the simulator's true trajectory, against `vfo-rt simulate`'s prediction of the same run.

    python3 -m tools.arrival                 # the full set: 24 missions x 4 plants
    python3 -m tools.arrival --missions simA,square --plants ideal,sluggish

Per plant: final pose within tolerance 2 s (vehicle time) after "Mission complete", every
way-point within eps (closest approach of the true path, in order), mission time (AUTO to
"Mission complete") against the ideal plant's, the largest commanded |u1| against VFO_WMAX,
and the offline prediction's error. Runs one mission at a time (a report, not a benchmark).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import random
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.plant import DiffDriveParams, DiffDrivePlant, IdealPlant, Plant
from vfo_rt.core.sensor import OdometrySensor, SensorParams
from vfo_rt.core.simulation import simulate
from vfo_rt.core.unicycle import wrap_pi
from vfo_rt.mavlink import modes
from vfo_rt.mavlink.params import ParamStore, controller_config
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import RouteSettings, build_route
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim

LOCAL, WP = mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT
REVERSE = mav.MAV_CMD_DO_SET_REVERSE
HOLD_AFTER_S = 2.0  # the final pose is judged this long after "Mission complete"
DIFF = ("--plant", "diffdrive", "--track-width", "0.3", "--wheel-radius", "0.05",
        "--wheel-max", "20")


@dataclass(frozen=True)
class PlantCase:
    name: str
    sim_args: tuple[str, ...]
    eps_m: float
    yaw_tol_rad: float  # the report's tolerance on the true final yaw
    params: dict[str, float]  # the service's parameters for this rover
    diff: DiffDriveParams | None = None
    sensor: SensorParams | None = None


_WHEELS = {"VFO_TRACK_W": 0.3, "VFO_WHEEL_MAX": 1.0}  # 20 rad/s x 0.05 m rim speed
PLANTS = (
    PlantCase("ideal", ("--plant", "ideal"), 0.005, 0.01, {"VFO_LAG_TAU": 0.0}),
    PlantCase("lag", (*DIFF, "--wheel-tau", "0.05", "--accel-max", "100"), 0.005, 0.01,
              {"VFO_LAG_TAU": 0.05, **_WHEELS}, DiffDriveParams(0.3, 0.05, 20.0, 0.05, 100.0)),
    PlantCase("noisy", (*DIFF, "--wheel-tau", "0.05", "--accel-max", "100", "--noise-pos",
                        "0.002", "--noise-yaw", "0.003", "--odom-delay", "1", "--odom-drop",
                        "0.05", "--seed", "7"), 0.05, 0.02,
              {"VFO_LAG_TAU": 0.05, **_WHEELS}, DiffDriveParams(0.3, 0.05, 20.0, 0.05, 100.0),
              SensorParams(0.002, 0.003, 1, 0.05, 7)),
    PlantCase("sluggish", (*DIFF, "--wheel-tau", "0.2", "--accel-max", "20"), 0.05, 0.01,
              {"VFO_LAG_TAU": 0.2, **_WHEELS}, DiffDriveParams(0.3, 0.05, 20.0, 0.2, 20.0)),
)


@dataclass
class Mission:
    name: str
    start: tuple[float, float, float]  # theta, x, y
    points: list[tuple[float, float, int]]  # x, y, sgn
    final_yaw_deg: float = math.nan

    def items(self, eps_m: float) -> list[MissionItem]:
        rows = [MissionItem(0, LOCAL, WP, x=self.start[1], y=self.start[2])]
        sgn = 1
        for i, (x, y, s) in enumerate(self.points):
            if s != sgn:
                rows.append(MissionItem(len(rows), mav.MAV_FRAME_MISSION, REVERSE,
                                        param1=1.0 if s < 0 else 0.0))
                sgn = s
            last = i == len(self.points) - 1
            rows.append(MissionItem(len(rows), LOCAL, WP, param2=eps_m, x=x, y=y,
                                    param4=self.final_yaw_deg if last else 0.0))
        return rows


def _paper(name: str) -> Mission:
    items = read_mission_file(builtin_mission(name))
    pts, sgn, yaw = [], 1, math.nan
    for it in items[1:]:
        if it.command == REVERSE:
            sgn = -1 if it.param1 == 1.0 else 1
        elif it.command == WP:
            pts.append((it.x, it.y, sgn))
            yaw = it.param4
    return Mission(name, (0.0, items[0].x, items[0].y), pts, yaw)


def missions(n_random: int = 20, seed: int = 14) -> list[Mission]:
    out = [_paper("simA"), _paper("simB")]
    rng = random.Random(seed)
    for k in range(n_random):
        pts, x, y = [], 0.0, 0.0
        for _ in range(rng.randint(3, 5)):
            a, d = rng.uniform(-math.pi, math.pi), rng.uniform(0.8, 2.0)
            x, y = x + d * math.cos(a), y + d * math.sin(a)
            pts.append((round(x, 3), round(y, 3), -1 if rng.random() < 0.25 else 1))
        out.append(Mission(f"rand{k:02d}", (round(rng.uniform(-math.pi, math.pi), 3), 0.0, 0.0),
                           pts, round(rng.uniform(-180.0, 180.0), 1)))
    out.append(Mission("square", (0.0, 0.0, 0.0),
                       [(2.0, 0.0, 1), (2.0, 2.0, 1), (0.0, 2.0, 1), (0.0, 0.0, 1)], -90.0))
    leg, a = 1.5, math.radians(75.0)  # legs at +-75 deg: 150 deg turns at every corner
    zig = [((i + 1) * leg * math.cos(a), leg * math.sin(a) if i % 2 == 0 else 0.0, 1)
           for i in range(5)]
    out.append(Mission("zigzag150", (0.0, 0.0, 0.0), zig))
    return out


@dataclass
class Run:
    mission: str
    plant: str
    time_s: float = math.nan  # AUTO to "Mission complete", vehicle time
    pos_err_m: float = math.nan  # true, HOLD_AFTER_S after completion
    yaw_err_rad: float = math.nan
    wp_ok: bool = False
    wp_worst_m: float = math.nan
    max_u1: float = math.nan
    predicted_s: float = math.nan
    log: str = ""  # the control log, for the lockstep repeatability check
    notes: list[str] = field(default_factory=list)


def service_params(case: PlantCase) -> dict[str, float]:
    """The service's defaults with the rover's own settings (what a user would set)."""
    store = ParamStore()
    vals: dict[str, float] = {k: float(v) for k, v in store.snapshot().items()}
    vals.update(case.params)
    return vals


def _closest(traj: list[tuple[float, ...]], x: float, y: float, i0: int) -> tuple[float, int]:
    """Closest approach of the path (chords between samples) to (x, y) from sample i0 on."""
    best, at = math.inf, i0
    for i in range(max(i0, 1), len(traj)):
        ax, ay, bx, by = traj[i - 1][2], traj[i - 1][3], traj[i][2], traj[i][3]
        dx, dy = bx - ax, by - ay
        dd = dx * dx + dy * dy
        t = 0.0 if dd == 0.0 else max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy) / dd))
        d = math.hypot(ax + t * dx - x, ay + t * dy - y)
        if d < best - 1e-12:
            best, at = d, i
    return best, at


def predict(m: Mission, case: PlantCase, vals: dict[str, float]) -> float:
    """`vfo-rt simulate`'s answer: the same plant, sensor and parameters, offline."""
    route = build_route(m.items(case.eps_m), RouteSettings(
        kp=vals["VFO_KP"], eta=vals["VFO_ETA"], u2_mps=vals["WP_SPEED"],
        eps_m=vals["WP_RADIUS"]), None, (m.start[1], m.start[2]))
    assert route.plan is not None
    plant: Plant = (DiffDrivePlant(case.diff, *m.start) if case.diff else IdealPlant(*m.start))
    sensor = OdometrySensor(case.sensor) if case.sensor else None
    r = simulate(route.plan, controller_config(vals), m.start, rate_hz=vals["VFO_RATE_HZ"],
                 t_max_s=300.0, plant=plant, sensor=sensor)
    return r.end_time_s if r.complete else math.nan


def fly(m: Mission, case: PlantCase, workdir: Path, timeout_s: float = 240.0,
        sim_extra: tuple[str, ...] = ()) -> Run:
    """One lockstep MAVLink run; the trajectory and control logs land in workdir."""
    run = Run(m.name, case.name)
    traj_f, ctl_f = workdir / "traj.csv", workdir / "control.jsonl"
    vals = service_params(case)
    start = "{},{},{}".format(*m.start)
    with Harness() as h:
        # --hold-idle and AUTO before arming: the run starts at the same vehicle time with the
        # same sensor draws however long the setup took, so two runs are the same.
        _sim, port = start_sim(h, "--lockstep", "--hold-idle", f"--start={start}",
                               "--log-trajectory", str(traj_f), *case.sim_args, *sim_extra)
        _svc, gport = start_service(h, port, "--clock", "vehicle", "--no-state",
                                    "--control-log", str(ctl_f))
        gcs = GroundStation(gport, harness=h)
        try:
            gcs.wait_heartbeat()
            gcs.ensure_params(vals)
            gcs.upload(m.items(case.eps_m))
            gcs.set_mode(modes.AUTO)
            gcs.arm()
            if not gcs.wait_text(r"Mission complete", timeout=timeout_s):
                run.notes.append("no Mission complete")
            elif "--duration" in sim_extra:  # end where the simulator stops, not at a wall time
                _sim.wait(timeout=timeout_s)
                time.sleep(0.5)  # the service takes the last samples
            else:  # let the vehicle run on for HOLD_AFTER_S of its own time
                t_done = None
                while True:
                    msg = gcs.recv(["LOCAL_POSITION_NED"], timeout=5.0)
                    if msg is None:
                        run.notes.append("no position after completion")
                        break
                    t = msg.time_boot_ms * 1e-3
                    t_done = t if t_done is None else t_done
                    if t >= t_done + HOLD_AFTER_S + 1.0:
                        break
        finally:
            gcs.close()
    return evaluate(run, m, case, vals, traj_f, ctl_f)


def evaluate(run: Run, m: Mission, case: PlantCase, vals: dict[str, float], traj_f: Path,
             ctl_f: Path) -> Run:
    run.log = ctl_f.read_text() if ctl_f.exists() else ""
    ticks = [json.loads(line) for line in run.log.splitlines() if line.strip()]
    with open(traj_f) as f:
        rows = [tuple(float(v) for v in r) for r in csv.reader(f) if r and r[0][0] != "t"]
    if not ticks or not rows:
        run.notes.append("no logs")
        return run
    run.max_u1 = max(abs(t["u1"]) for t in ticks)
    done = next((t["t"] for t in ticks if t.get("complete")), None)
    if done is not None:
        run.time_s = done - ticks[0]["t"]
        at = done + HOLD_AFTER_S
        th, x, y = next(((r[1], r[2], r[3]) for r in rows if r[0] >= at - 1e-9), rows[-1][1:4])
        gx, gy, _ = m.points[-1]
        run.pos_err_m = math.hypot(x - gx, y - gy)
        route = build_route(m.items(case.eps_m), RouteSettings(
            kp=vals["VFO_KP"], eta=vals["VFO_ETA"], u2_mps=vals["WP_SPEED"],
            eps_m=vals["WP_RADIUS"]), None, (m.start[1], m.start[2]))
        assert route.plan is not None
        run.yaw_err_rad = abs(wrap_pi(route.plan.theta_rad[-1] - th))
    i, worst = 0, 0.0
    for x, y, _s in m.points:
        d, i = _closest(rows, x, y, i)
        worst = max(worst, d)
    run.wp_worst_m = worst
    run.wp_ok = worst <= case.eps_m + 1e-9
    run.predicted_s = predict(m, case, vals)
    return run


def table(runs: list[Run]) -> str:
    ideal = {r.mission: r.time_s for r in runs if r.plant == "ideal"}
    lines = ["| plant | eps | final pose in tol (2 s after) | worst pos / yaw | every WP "
             "within eps | time vs ideal (worst) | max abs u1 / limit | simulate error (worst) |",
             "|---|---|---|---|---|---|---|---|"]
    for case in PLANTS:
        rs = [r for r in runs if r.plant == case.name]
        if not rs:
            continue
        ok = sum(r.pos_err_m <= case.eps_m and r.yaw_err_rad <= case.yaw_tol_rad for r in rs)
        wp = sum(r.wp_ok for r in rs)
        ratio = [r.time_s / ideal[r.mission] - 1.0 for r in rs if r.mission in ideal]
        pred = [abs(r.predicted_s / r.time_s - 1.0) for r in rs]
        lim = service_params(case)["VFO_WMAX"]
        lines.append(
            f"| {case.name} | {case.eps_m * 1e3:g} mm | {ok}/{len(rs)} | "
            f"{max(r.pos_err_m for r in rs) * 1e3:.1f} mm / {max(r.yaw_err_rad for r in rs):.4f}"
            f" rad | {wp}/{len(rs)} (worst {max(r.wp_worst_m for r in rs) * 1e3:.1f} mm) | "
            f"{max(ratio, default=math.nan) * 100:+.1f} % | "
            f"{max(r.max_u1 for r in rs):.3f} / {lim:.3f} | {max(pred) * 100:.2f} % |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", help="comma-separated names (default: all 24)")
    ap.add_argument("--plants", help="comma-separated: ideal,lag,noisy,sluggish (default all)")
    ap.add_argument("--jobs", type=int, default=1, help="only 1: runs are sequential")
    ap.add_argument("--json", type=Path, help="also write every run here")
    a = ap.parse_args(argv)
    if a.jobs != 1:
        ap.error("--jobs must be 1 (the machine is shared)")
    ms = missions()
    if a.missions:
        want = a.missions.split(",")
        ms = [m for m in ms if m.name in want]
    cases = [c for c in PLANTS if not a.plants or c.name in a.plants.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            for m in ms:
                d = Path(tmp) / f"{case.name}-{m.name}"
                d.mkdir()
                r = fly(m, case, d)
                runs.append(r)
                print(f"{case.name:9} {m.name:10} t {r.time_s:7.2f} s pred {r.predicted_s:7.2f}"
                      f" pos {r.pos_err_m * 1e3:6.2f} mm yaw {r.yaw_err_rad:.4f} wp "
                      f"{r.wp_worst_m * 1e3:5.1f} mm u1 {r.max_u1:.3f} {' '.join(r.notes)}",
                      file=sys.stderr, flush=True)
    print(table(runs))
    if a.json:
        a.json.write_text(json.dumps([as_dict(r) for r in runs], indent=1))
    return 0


def as_dict(r: Run) -> dict[str, Any]:
    return {k: v for k, v in vars(r).items() if k != "log"}


if __name__ == "__main__":
    sys.exit(main())
