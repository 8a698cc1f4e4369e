"""The demo's report (see vfo_rt/cli/demo.py): the paper's figures, the table of planned
orientations and pass times, the final pose and the plots."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vfo_rt.core.planner import Plan

if TYPE_CHECKING:
    from vfo_rt.cli.demo import Mission, RunLog

# The paper's Section 6 (Tables 1-4): tau_i by way-point index, tau_N, theta_t1..theta_tN.
PAPER: dict[str, dict[str, Any]] = {
    "sima": {"name": "SimA", "tau": {2: 12.9, 3: 16.4, 4: 19.4}, "tau_n": 39.6,
             "theta_t": (-1.5, 1.05, -1.17, 0.01, 1.57)},
    "simb": {"name": "SimB", "tau": {2: 13.1, 3: 16.6, 4: 19.6}, "tau_n": 39.8,
             "theta_t": (-5.02, -3.31, -1.17, 0.01, 1.57)},
}


def pass_times_from_log(plan: Plan, trace: dict[str, list]) -> dict[int, float]:
    """Way-point index -> time it was passed: the first sample after which the active segment
    index is past it, relative to the first logged sample."""
    out: dict[int, float] = {}
    seg, t = trace.get("segment") or [], trace.get("t") or []
    if not t:
        return out
    for k in range(1, len(seg)):
        for i in range(int(seg[k - 1]), int(seg[k])):
            out.setdefault(i, t[k] - t[0])
    return out


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def report(m: Mission, log: RunLog, trace: dict[str, list], say: Callable[[str], None],
           ) -> dict[str, Any]:
    plan = m.plan
    paper = PAPER.get(m.key)
    seq_to_i = {w.seq: i for i, w in enumerate(plan.waypoints, start=1)}
    passed = {seq_to_i[s]: t for s, t in log.reached.items() if s in seq_to_i}
    for i, t in pass_times_from_log(plan, trace).items():
        passed.setdefault(i, t)  # a text lost on UDP: fall back to the control log
    n = plan.n
    title = paper["name"] if paper else m.key
    say("")
    if paper:
        say(f"{title}: planned orientations and pass times (paper = Michalek & Kozlowski 2009)")
        say(f"{'wp':>3} {'seq':>4} {'x_m':>7} {'y_m':>7}  {'theta_t':>8} {'paper':>7}  "
            f"{'kind':7}  {'passed_s':>8} {'paper_s':>8}")
    else:  # a user's own mission: the paper has nothing to compare with
        say(f"{title}: planned orientations and pass times")
        say(f"{'wp':>3} {'seq':>4} {'x_m':>7} {'y_m':>7}  {'theta_t':>8}  {'kind':7}  "
            f"{'passed_s':>8}")
    for i, (w, th) in enumerate(zip(plan.waypoints, plan.theta_rad), start=1):
        row = f"{i:>3} {w.seq:>4} {w.x_m:>7.3f} {w.y_m:>7.3f}  {th:>8.3f}"
        kind = f"{'given' if i == n else 'planned':7}  {_fmt(passed.get(i)):>8}"
        if paper:
            p_th = paper["theta_t"][i - 1] if i <= len(paper["theta_t"]) else None
            p_tau = paper["tau_n"] if i == n else paper["tau"].get(i)
            say(f"{row} {_fmt(p_th):>7}  {kind} {_fmt(p_tau, '.1f'):>8}")
        else:
            say(f"{row}  {kind}")
    tau_n = log.tau_n if log.tau_n is not None else passed.get(n)
    p_tn = paper["tau_n"] if paper else None
    say(f"mission time tau_N: {_fmt(tau_n)} s" + (f" (paper {p_tn:.1f} s)" if p_tn else ""))
    if log.reached_msgs:
        say("MISSION_ITEM_REACHED seq: " + " ".join(str(q) for q in log.reached_msgs))
    res: dict[str, Any] = {"passed": passed, "tau_n": tau_n, "complete": log.complete}
    pose, src = log.final_pose, "telemetry"
    if pose is None and trace.get("t"):
        pose, src = (trace["theta"][-1], trace["x"][-1], trace["y"][-1]), "last control-log sample"
    if pose is not None:
        last = plan.waypoints[-1]
        th, x, y = pose
        e_pos = math.hypot(last.x_m - x, last.y_m - y)
        e_th = math.remainder(plan.theta_rad[-1] - th, 2.0 * math.pi)
        say(f"final pose ({src}): theta {th:.4f} rad, x {x:.4f} m, y {y:.4f} m; errors: "
            f"position {e_pos:.4f} m, orientation {e_th:.2e} rad")
        res.update(final_position_error_m=e_pos, final_orientation_error_rad=e_th)
    if trace.get("t"):
        res["end_time_s"] = trace["t"][-1] - trace["t"][0]
    if log.done_wall_s and log.auto_wall_s:
        wall = log.done_wall_s - log.auto_wall_s
        rate = f" ({res['end_time_s'] / wall:.1f}x real time)" if "end_time_s" in res and wall > 0 else ""
        say(f"driving took {wall:.1f} s wall{rate}")
    return res


def write_plots(m: Mission, trace: dict[str, list], out_dir: Path,
                say: Callable[[str], None]) -> list[Path]:
    from vfo_rt.cli import plots
    from vfo_rt.core.controller import LIMIT_NAMES

    files = [out_dir / "path.png", out_dir / "errors.png", out_dir / "inputs.png"]
    try:
        plots.plot_path(m.plan, trace, files[0])
        plots.plot_errors(m.plan, trace, files[1])
        plots.plot_inputs(trace, files[2], LIMIT_NAMES)
    except plots.PlotError as exc:
        say(f"no plots: {exc}")
        return []
    say("wrote " + ", ".join(str(f) for f in files))
    return files
