"""Figures in the style of the paper's Figs. 4-7, plus readers for the logs they are drawn from.

matplotlib is optional (`pip install vfo-rt[plot]`) and imported only when a figure is drawn,
always with the Agg backend so that plotting works on a headless rover or CI machine.

Path axes follow the paper by default: x (north) horizontal, y (east) vertical, equal aspect,
so a heading theta points along (cos theta, sin theta) on the page; `north_up=True` draws a map
instead (east right, north up), for missions given in latitude/longitude. The .tlog reader is
in `tlog_trace`.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from vfo_rt.cli.tlog_trace import trace_from_tlog as trace_from_tlog  # its home before
from vfo_rt.core.planner import Plan

Trace = dict[str, list[Any]]
LOG_KEYS = ("t", "theta", "x", "y", "segment", "theta_a", "e_norm", "u1", "u2", "limit")
_INT_KEYS = frozenset({"segment", "limit"})
_LOG_FLOOR = 1e-6  # |e| below this is drawn at the floor: log axes cannot show 0


class PlotError(RuntimeError):
    """matplotlib missing, or nothing to draw."""


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise PlotError("matplotlib is needed: pip install vfo-rt[plot]") from None
    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")  # files only: never open a window or need a display
    import matplotlib.pyplot as plt

    return plt


def wrap_pi(a: float) -> float:
    return math.remainder(a, 2.0 * math.pi)


# --- drawing helpers (one axes each) ----------------------------------------------------------


def _extent(plan: Plan | None, trace: Trace | None) -> float:
    xs: list[float] = []
    ys: list[float] = []
    if plan is not None:
        xs += [w.x_m for w in plan.waypoints]
        ys += [w.y_m for w in plan.waypoints]
        if plan.start_xy is not None:
            xs.append(plan.start_xy[0])
            ys.append(plan.start_xy[1])
    if trace:
        xs += list(trace.get("x", ()))
        ys += list(trace.get("y", ()))
    if not xs:
        return 1.0
    return max(max(xs) - min(xs), max(ys) - min(ys), 1e-3)


def _axes(north_up: bool) -> Callable[[float, float], tuple[float, float]]:
    """(north, east) -> plot (horizontal, vertical): the paper's x right, y up, or north-up
    (east right) as a map of a global mission is read."""
    return (lambda n, e: (e, n)) if north_up else (lambda n, e: (n, e))


def draw_plan(ax: Any, plan: Plan, arrow_m: float | None = None, north_up: bool = False) -> None:
    """Way-points, straight segments and the orientations theta_ti (planned vs given)."""
    L = arrow_m if arrow_m is not None else 0.08 * _extent(plan, None)
    xy = _axes(north_up)
    pts = [xy(w.x_m, w.y_m) for w in plan.waypoints]
    if plan.start_xy is not None:
        pts.insert(0, xy(*plan.start_xy))
        ax.plot(*pts[0], "ks", ms=6, mfc="none", label="start")
    ax.plot([p[0] for p in pts], [p[1] for p in pts], ":", color="0.5", lw=1.0,
            label="straight segments")
    n = plan.n
    for i, (w, th) in enumerate(zip(plan.waypoints, plan.theta_rad), start=1):
        given = i == n  # only theta_tN comes from the user; S0-S7 plan the others
        (h0, v0), (h1, v1) = xy(w.x_m, w.y_m), xy(w.x_m + L * math.cos(th), w.y_m + L * math.sin(th))
        ax.plot([h0, h1], [v0, v1],
                "-", color="tab:blue" if given else "tab:red", lw=2.5 if given else 1.8,
                label=("given $\\theta_{tN}$" if given else "planned $\\theta_{ti}$")
                if i in (1, n) else None)
        ax.plot(h0, v0, "o", ms=5, mfc="white", mec="k", zorder=3)
        ax.annotate(str(i), (h0, v0), textcoords="offset points", xytext=(5, -11),
                    fontsize=8)


def _draw_path(ax: Any, plan: Plan | None, trace: Trace | None, north_up: bool = False,
               path_label: str = "path") -> None:
    xy = _axes(north_up)
    if trace and trace.get("x"):
        hs, vs = zip(*(xy(x, y) for x, y in zip(trace["x"], trace["y"], strict=True)))
        ax.plot(hs, vs, "-", color="k", lw=1.2, label=path_label)
        th = trace.get("theta")
        if th:  # a few heading marks along the path, like the robot sketches of Figs. 4-5
            L = 0.05 * _extent(plan, trace)
            xs, ys = trace["x"], trace["y"]
            step = max(1, len(xs) // 25)
            for k in range(0, len(xs), step):
                (h0, v0) = xy(xs[k], ys[k])
                (h1, v1) = xy(xs[k] + L * math.cos(th[k]), ys[k] + L * math.sin(th[k]))
                ax.plot([h0, h1], [v0, v1],
                        "-", color="tab:green", lw=0.8, label="heading" if k == 0 else None)
    if plan is not None:
        draw_plan(ax, plan, north_up=north_up)
    if north_up:
        ax.set_xlabel("east [m]")
        ax.set_ylabel("north [m]")
    else:
        ax.set_xlabel("x (north) [m]")
        ax.set_ylabel("y (east) [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)


def posture_errors(plan: Plan, trace: Trace) -> tuple[list[float], list[float], list[float]]:
    """e = q_ti - q toward the active way-point i (the trace's segment), e_theta wrapped."""
    n = plan.n
    wps, ths = plan.waypoints, plan.theta_rad
    eth: list[float] = []
    ex: list[float] = []
    ey: list[float] = []
    for s, th, x, y in zip(trace["segment"], trace["theta"], trace["x"], trace["y"]):
        i = min(max(int(s), 1), n) - 1
        eth.append(wrap_pi(ths[i] - th))
        ex.append(wps[i].x_m - x)
        ey.append(wps[i].y_m - y)
    return eth, ex, ey


def _switch_times(trace: Trace) -> list[tuple[float, int]]:
    """(time, way-point passed) wherever the active segment index advances."""
    out = []
    seg, t = trace.get("segment"), trace.get("t")
    if not seg or not t:
        return out
    for k in range(1, len(seg)):
        if seg[k] != seg[k - 1]:
            out.append((t[k], int(seg[k - 1])))
    return out


def _mark_switches(ax: Any, trace: Trace, labels: bool = False) -> None:
    for t, i in _switch_times(trace):
        ax.axvline(t, color="0.6", lw=0.7, ls="--")
        if labels:
            ax.annotate(f"$\\tau_{{{i}}}$", (t, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(2, -10), textcoords="offset points", fontsize=8, color="0.4")


def _error_series(plan: Plan | None, trace: Trace) -> list[tuple[str, list[float]]]:
    if plan is not None and trace.get("segment"):
        eth, ex, ey = posture_errors(plan, trace)
        return [("$e_\\theta$ [rad]", eth), ("$e_x$ [m]", ex), ("$e_y$ [m]", ey)]
    # Without the plan only what the controller logged: ||e|| and theta_a - theta.
    out = []
    if trace.get("theta_a") and trace.get("theta"):
        out.append(("$\\theta_a-\\theta$ [rad]",
                    [wrap_pi(a - b) for a, b in zip(trace["theta_a"], trace["theta"])]))
    if trace.get("e_norm"):
        out.append(("$\\|e\\|$ [m]", list(trace["e_norm"])))
    return out


def _draw_errors(ax_lin: Any, ax_log: Any, plan: Plan | None, trace: Trace) -> bool:
    t = trace.get("t") or []
    series = _error_series(plan, trace)
    if not t or not series:
        return False
    for name, e in series:
        ax_lin.plot(t, e, lw=1.0, label=name)
        ax_log.semilogy(t, [max(abs(v), _LOG_FLOOR) for v in e], lw=1.0, label=name)
    ax_lin.set_ylabel("posture error")
    ax_log.set_ylabel("|error| (log)")
    ax_lin.set_title("errors toward the active way-point", fontsize=9)
    for ax in (ax_lin, ax_log):
        _mark_switches(ax, trace, labels=ax is ax_lin)
        ax.grid(True, lw=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_xlabel("t [s]")
    return True


def _shade_limits(ax: Any, trace: Trace, limit_names: Sequence[str] | None) -> None:
    """Grey bands where an actuator limit scaled the command."""
    lim, t = trace.get("limit"), trace.get("t")
    if not lim or not t:
        return
    named: set[int] = set()
    k = 0
    while k < len(lim):
        if not lim[k]:
            k += 1
            continue
        j = k
        while j + 1 < len(lim) and lim[j + 1] == lim[k]:
            j += 1
        code = int(lim[k])
        name = (limit_names[code] if limit_names and 0 <= code < len(limit_names)
                else f"limit {code}")
        ax.axvspan(t[k], t[j], color="0.85", lw=0,
                   label=f"limited: {name}" if code not in named else None)
        named.add(code)
        k = j + 1


def _draw_inputs(ax1: Any, ax2: Any, trace: Trace, limit_names: Sequence[str] | None) -> bool:
    t = trace.get("t") or []
    if not t or not trace.get("u1") or not trace.get("u2"):
        return False
    for ax, key, label in ((ax1, "u1", "$u_1$ [rad/s]"), (ax2, "u2", "$u_2$ [m/s]")):
        _shade_limits(ax, trace, limit_names)
        ax.plot(t, trace[key], lw=1.0, color="tab:purple", label=label)
        _mark_switches(ax, trace)
        ax.set_ylabel(label)
        ax.set_xlabel("t [s]")
        ax.grid(True, lw=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
    ax1.set_title("control inputs", fontsize=9)
    return True


def _save(fig: Any, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(path), dpi=110)
    _pyplot().close(fig)


# --- figures ----------------------------------------------------------------------------------


def _draw_corridor(ax: Any, plan: Plan, corridor_m: float, north_up: bool) -> None:
    """The band within corridor_m of the polyline: a disc at each vertex and a rectangle along
    each segment, filled (their union is the band)."""
    from matplotlib.patches import Circle, Polygon

    xy = _axes(north_up)
    pts = [w for w in ((plan.start_xy,) if plan.start_xy else ())]
    pts += [(w.x_m, w.y_m) for w in plan.waypoints]
    style = {"facecolor": "tab:green", "alpha": 0.12, "edgecolor": "none"}
    for k, (x, y) in enumerate(pts):
        ax.add_patch(Circle(xy(x, y), corridor_m, **style,
                            label=f"corridor {corridor_m:g} m" if k == 0 else None))
    for (ax_, ay), (bx, by) in zip(pts, pts[1:]):
        d = math.hypot(bx - ax_, by - ay)
        if d == 0.0:
            continue
        nx, ny = -(by - ay) / d * corridor_m, (bx - ax_) / d * corridor_m
        quad = [(ax_ + nx, ay + ny), (bx + nx, by + ny), (bx - nx, by - ny), (ax_ - nx, ay - ny)]
        ax.add_patch(Polygon([xy(x, y) for x, y in quad], closed=True, **style))


def plot_plan(plan: Plan, path: str | Path, north_up: bool = False,
              predicted_xy: tuple[Sequence[float], Sequence[float]] | None = None,
              corridor_m: float = 0.0,
              fence_shapes: Sequence[Sequence[tuple[float, float]]] = (),
              title: str | None = None) -> None:
    """Way-points, straight segments and orientations (Figs. 4-5 without a path); with
    `predicted_xy` the predicted path, with corridor_m > 0 the corridor band around the
    polyline, and `fence_shapes` (closed polylines of (x north, y east) in local metres, e.g.
    a geofence's polygons and circles as polygons) drawn as outlines."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    xy = _axes(north_up)
    if corridor_m > 0.0:
        _draw_corridor(ax, plan, corridor_m, north_up)
    for k, shape in enumerate(fence_shapes):
        pts = [xy(x, y) for x, y in shape]
        if pts:
            pts.append(pts[0])
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "-", color="tab:orange", lw=1.2,
                    label="fence" if k == 0 else None)
    trace = None
    if predicted_xy is not None:
        trace = {"x": list(predicted_xy[0]), "y": list(predicted_xy[1])}
    _draw_path(ax, plan, trace, north_up, path_label="predicted path")
    etas = "per segment" if plan.etas is not None else f"{plan.eta:g}"
    ax.set_title(title or f"VFO plan: {plan.n} way-points, kp={plan.kp:g}, eta={etas}",
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def plot_path(plan: Plan | None, trace: Trace, path: str | Path, north_up: bool = False) -> None:
    """The driven path over the plan (Figs. 4-5)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    _draw_path(ax, plan, trace, north_up)
    fig.tight_layout()
    _save(fig, path)


def plot_errors(plan: Plan | None, trace: Trace, path: str | Path) -> None:
    """Posture errors vs time, linear and log |e| (Figs. 6-7)."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    if not _draw_errors(a, b, plan, trace):
        plt.close(fig)
        raise PlotError("the log has no samples to draw errors from")
    fig.tight_layout()
    _save(fig, path)


def plot_inputs(trace: Trace, path: str | Path, limit_names: Sequence[str] | None = None) -> None:
    """u1, u2 vs time, with the intervals where a limit acted shaded."""
    plt = _pyplot()
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    if not _draw_inputs(a, b, trace, limit_names):
        plt.close(fig)
        raise PlotError("the log has no u1/u2 samples")
    fig.tight_layout()
    _save(fig, path)


def plot_run(plan: Plan | None, trace: Trace, path: str | Path,
             limit_names: Sequence[str] | None = None, north_up: bool = False) -> None:
    """One PNG: the path on top, errors (linear, log) and inputs below. Panels whose data the
    trace lacks (e.g. no u1/u2 in a .tlog without setpoints) are left out."""
    if not trace.get("t"):
        raise PlotError("the trace has no samples")
    plt = _pyplot()
    has_err = bool(_error_series(plan, trace))
    has_u = bool(trace.get("u1")) and bool(trace.get("u2"))
    rows = 1 + int(has_err) + int(has_u)
    fig = plt.figure(figsize=(11, 5.5 + 3.2 * (rows - 1)))
    gs = fig.add_gridspec(rows, 2, height_ratios=[1.7] + [1.0] * (rows - 1))
    _draw_path(fig.add_subplot(gs[0, :]), plan, trace, north_up)
    r = 1
    if has_err:
        _draw_errors(fig.add_subplot(gs[r, 0]), fig.add_subplot(gs[r, 1]), plan, trace)
        r += 1
    if has_u:
        _draw_inputs(fig.add_subplot(gs[r, 0]), fig.add_subplot(gs[r, 1]), trace, limit_names)
    fig.tight_layout()
    _save(fig, path)


# --- readers ----------------------------------------------------------------------------------


def _number(key: str, text: Any) -> float | int:
    v = float(text)
    return int(v) if key in _INT_KEYS and v.is_integer() else v


def load_control_log(path: str | Path) -> Trace:
    """The service's per-tick control log: JSON lines or CSV with a header, keys LOG_KEYS.

    A last line cut short (the service was killed mid-write) is dropped; any other bad line
    is an error naming the line."""
    p = Path(path)
    text = p.read_text()
    out: Trace = {}
    stripped = text.lstrip()
    if not stripped:
        return {k: [] for k in LOG_KEYS}
    if stripped.startswith("{"):
        lines = text.splitlines()
        last = max((i for i, ln in enumerate(lines) if ln.strip()), default=-1)
        rows: list[dict[str, Any]] = []
        for i, ln in enumerate(lines):
            if not ln.strip():
                continue
            try:
                obj = json.loads(ln)
            except json.JSONDecodeError as exc:
                if i == last:
                    break
                raise ValueError(f"{p}:{i + 1}: not a JSON object: {exc.msg}") from None
            if not isinstance(obj, dict):
                raise ValueError(f"{p}:{i + 1}: not a JSON object")
            rows.append(obj)
        header = list(rows[0]) if rows else []
    else:
        reader = csv.DictReader(text.splitlines())
        rows = list(reader)
        header = [k for k in reader.fieldnames or () if k]
        if rows and None in rows[-1].values():  # cut short: fewer fields than the header
            rows.pop()
    keys = [k for k in LOG_KEYS if k in header] + [k for k in header if k not in LOG_KEYS]
    for k in keys:
        out[k] = []
    for n, row in enumerate(rows, start=2):
        for k in keys:
            v = row.get(k)
            try:
                out[k].append(_number(k, v) if v is not None else math.nan)
            except (TypeError, ValueError):
                raise ValueError(f"{p}: row {n}: {k}={v!r} is not a number") from None
    return out


def relative_time(trace: Trace) -> Trace:
    """A copy with t counted from the first sample: the mission's own clock, as in the paper's
    figures (the control log stamps the firmware's time since boot)."""
    t = trace.get("t") or []
    out = dict(trace)
    if t:
        t0 = t[0]
        out["t"] = [v - t0 for v in t]
    return out
