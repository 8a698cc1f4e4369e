"""`vfo-rt evaluate`: the offline simulator over missions x parameter values, in parallel.

Each run is planned as the service plans an upload (`prepare_mission`, the service's
parameters: defaults, --paper, then the run's --grid values) and driven by `simulate`. Rows
come in a fixed order (missions in the order given x the grid's cartesian product), each a
pure function of its key, so --jobs and --engine change the speed, never a number.
"""

from __future__ import annotations

import argparse
import csv
import difflib
import itertools
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vfo_rt.cli.eval_jobs import (
    ENGINES,
    METRIC_KEYS,
    PLANT_KEYS,
    EngineMissing,
    Run,
    execute,
    run_seed,
)
from vfo_rt.cli.sim_plant import add_plant_options
from vfo_rt.mavlink.params import PAPER_PARAMS, PARAM_DEFS, ParamStore, Value
from vfo_rt.mission.files import MissionFileError, read_mission_file, resolve_mission
from vfo_rt.mission.items import MissionItem

MISSION_SUFFIXES = (".waypoints", ".plan")
ROWS_LIMIT = 50  # past this many runs, only the summary unless --rows
# The paper's setting as parameter values (as `vfo-rt simulate --paper`): 100 Hz, tight yaw.
PAPER_VALUES: dict[str, Value] = {**PAPER_PARAMS, "VFO_RATE_HZ": 100, "VFO_YAW_TOL": 1e-3}


class UsageError(ValueError):
    """Bad command-line input, found before anything runs."""


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UsageError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise UsageError(f"not a finite number: {text!r}")
    return v


def parse_grid(specs: Sequence[str]) -> list[tuple[str, list[Value]]]:
    """--grid PARAM=v1,v2,... or PARAM=LO:HI:N (N values evenly, ends included), each value
    range-checked against the parameter table. Raises UsageError."""
    ranges = ParamStore(cross_checks=())  # the table's types and ranges, no relations
    names = [d.name for d in PARAM_DEFS]
    out: list[tuple[str, list[Value]]] = []
    for spec in specs:
        name, sep, rest = spec.partition("=")
        name = name.strip().upper()
        if not sep or not name or not rest.strip():
            raise UsageError(f"--grid {spec!r}: expected PARAM=v1,v2,... or PARAM=LO:HI:N")
        if name not in ranges:
            close = difflib.get_close_matches(name, names, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise UsageError(f"--grid {spec!r}: unknown parameter {name}{hint}")
        if any(n == name for n, _ in out):
            raise UsageError(f"--grid {name} given twice")
        parts = rest.split(":")
        if len(parts) == 3:
            lo, hi, count = _number(parts[0]), _number(parts[1]), _number(parts[2])
            if not (count.is_integer() and count >= 1):
                raise UsageError(f"--grid {spec!r}: N must be a whole number >= 1")
            k = int(count)
            raw = [lo + (hi - lo) * i / (k - 1) if k > 1 else lo for i in range(k)]
        elif len(parts) == 1:
            raw = [_number(p) for p in rest.split(",")]
        else:
            raise UsageError(f"--grid {spec!r}: expected PARAM=v1,v2,... or PARAM=LO:HI:N")
        defn = ranges.definition(name)
        values: list[Value] = []
        for v in raw:
            ok, why = ranges.check(name, v)
            if not ok:
                raise UsageError(f"--grid {name}={v:g}: {why}")
            values.append(int(v) if defn.is_int else v)
        if len(set(values)) != len(values):
            raise UsageError(f"--grid {name}: a value is repeated")
        out.append((name, values))
    return out


def grid_points(grid: Sequence[tuple[str, list[Value]]], base: dict[str, Value]
                ) -> list[tuple[tuple[str, Value], ...]]:
    """The cartesian product in --grid order (the last parameter varies fastest), each point
    checked with the base values as the service checks a set (eta < kp...)."""
    points = [tuple(zip([n for n, _ in grid], combo, strict=True))
              for combo in itertools.product(*(vals for _, vals in grid))]
    for point in points:
        store = ParamStore()
        problems = store.load({**base, **dict(point)})
        if problems:
            where = ", ".join(f"{n}={v:g}" for n, v in point) or "the base values"
            raise UsageError(f"grid point {where}: {problems[0]}")
    return points


def load_missions(args: argparse.Namespace) -> dict[str, list[MissionItem]]:
    """name -> items, in the order given (a directory: its mission files by name)."""
    paths: list[Path] = []
    for m in args.missions:
        p = Path(m)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix.lower() in MISSION_SUFFIXES)
            if not found:
                raise UsageError(f"{m}: no .waypoints or .plan files in this directory")
            paths.extend(found)
        else:
            paths.append(resolve_mission(m))
    out: dict[str, list[MissionItem]] = {}
    for p in paths:
        name = p.stem if p.stem not in out else str(p)
        if name in out:
            raise UsageError(f"{p}: given twice")
        out[name] = read_mission_file(p)
    if args.mission_set is not None:
        from vfo_rt.testing.mission_set import mission_set

        n_random, seed = args.mission_set
        for name, items in mission_set(n_random, seed).items():
            key = name if name not in out else f"set:{name}"
            out[key] = items
    if not out:
        raise UsageError("no missions: give mission files, a directory or --mission-set N")
    return out


def _mission_set_spec(text: str) -> tuple[int, int]:
    from vfo_rt.testing.mission_set import DEFAULT_SEED

    n, _, seed = text.partition(":")
    try:
        out = int(n), (int(seed) if seed else DEFAULT_SEED)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or N:SEED, got {text!r}") from None
    if out[0] < 0:
        raise argparse.ArgumentTypeError(f"N must be >= 0, got {out[0]}")
    return out


def summarize(rows: Sequence[dict[str, Any]], grid_names: Sequence[str]) -> list[dict[str, Any]]:
    """One line per grid point (in grid order): counts, and mean/max over its runs."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[n] for n in grid_names), []).append(r)
    out = []
    for key, rs in groups.items():
        s: dict[str, Any] = dict(zip(grid_names, key, strict=True))
        s.update(runs=len(rs), refused=sum(1 for r in rs if r["error"]),
                 completed=sum(1 for r in rs if r["complete"]),
                 within_eps=sum(1 for r in rs if r["all_within_eps"]))
        for k in ("duration_s", "path_ratio", "max_dev_m"):
            vals = [r[k] for r in rs if not math.isnan(r[k])]
            s[f"mean_{k}"] = sum(vals) / len(vals) if vals else math.nan
            s[f"max_{k}"] = max(vals) if vals else math.nan
        out.append(s)
    return out


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _table(rows: Sequence[dict[str, Any]], cols: Sequence[tuple[str, str]]) -> str:
    cells = [[_cell(r[k]) for k, _ in cols] for r in rows]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, (_, h) in enumerate(cols)]
    lines = ["  ".join(h.rjust(w) for (_, h), w in zip(cols, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(cs, widths, strict=True)) for cs in cells]
    return "\n".join(lines)


RUN_COLS = (("complete", "done"), ("all_within_eps", "in_eps"), ("duration_s", "time_s"),
            ("path_length_m", "path_m"), ("path_ratio", "ratio"), ("max_dev_m", "max_dev_m"),
            ("max_abs_u1_radps", "max_u1"), ("max_abs_u2_mps", "max_u2"),
            ("final_position_error_m", "pos_err_m"), ("final_orientation_error_rad", "yaw_err"))
SUMMARY_COLS = (("runs", "runs"), ("refused", "refused"), ("completed", "done"),
                ("within_eps", "in_eps"),
                ("mean_duration_s", "time_mean"), ("max_duration_s", "time_max"),
                ("mean_path_ratio", "ratio_mean"), ("max_path_ratio", "ratio_max"),
                ("mean_max_dev_m", "dev_mean_m"), ("max_max_dev_m", "dev_max_m"))


def write_csv(path: str, rows: Sequence[dict[str, Any]], grid_names: Sequence[str]) -> None:
    fields = ["mission", *grid_names, "seed", "error", *METRIC_KEYS]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def _json_safe(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def cmd_evaluate(args: argparse.Namespace) -> int:
    try:
        if args.jobs is not None and args.jobs < 1:
            raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
        if not (math.isfinite(args.t_max) and args.t_max > 0):
            raise UsageError(f"--t-max must be > 0, got {args.t_max}")
        if args.csv and not Path(args.csv).resolve().parent.is_dir():
            raise UsageError(f"--csv {args.csv}: no such directory")
        grid = parse_grid(args.grid)
        base: dict[str, Value] = {d.name: d.default for d in PARAM_DEFS}
        if args.paper:
            base.update(PAPER_VALUES)
        points = grid_points(grid, base)
        missions = load_missions(args)
    except (UsageError, OSError, MissionFileError) as exc:
        print(f"vfo-rt evaluate: {exc}", file=sys.stderr)
        return 2
    plant_opts = {k: getattr(args, k) for k in PLANT_KEYS}
    runs = [Run(i, name, point, run_seed(args.seed, name, point))
            for i, (name, point) in enumerate(itertools.product(missions, points))]
    try:
        rows = execute(runs, missions, base, plant_opts, args.t_max, engine=args.engine,
                       workers=args.jobs, address=args.address, progress=not args.no_progress)
    except EngineMissing as exc:
        print(f"vfo-rt evaluate: {exc}", file=sys.stderr)
        return 2
    names = [n for n, _ in grid]
    summary = summarize(rows, names)
    if args.csv:
        write_csv(args.csv, rows, names)
        print(f"wrote {args.csv} ({len(rows)} runs)", file=sys.stderr)
    if args.json:
        doc = {"grid": {n: v for n, v in grid}, "runs": rows, "summary": summary}
        print(json.dumps(_clean(doc), indent=2, allow_nan=False))
        return 0
    key_cols = [(n, n) for n in names]
    if args.rows or len(rows) <= ROWS_LIMIT:
        print(_table(rows, [("mission", "mission"), *key_cols, *RUN_COLS]))
        for r in rows:
            if r["error"]:
                where = " ".join([r["mission"], *(f"{n}={r[n]:g}" for n in names)])
                print(f"{where}: {r['error']}")
        print()
    print(f"summary over {len(missions)} missions x {len(points)} grid points = {len(rows)} runs")
    print(_table(summary, [*key_cols, *SUMMARY_COLS]))
    return 0


def _clean(v: Any) -> Any:
    """JSON without NaN/inf (null instead): strict parsers reject them."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return _json_safe(v)


def register(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser(
        "evaluate", help="simulate missions x parameter values in parallel, with metrics",
        description="Run the offline simulator over missions x parameter values (the "
                    "cartesian product of the --grid options), as the service would plan "
                    "and drive them, and report per-run metrics and a summary per grid point. "
                    "The rows are the same whatever --jobs and --engine.")
    e.add_argument("missions", nargs="*", metavar="MISSION",
                   help="mission files (.waypoints, .plan), built-in names (simA, simB) or "
                        "directories of mission files")
    e.add_argument("--mission-set", type=_mission_set_spec, metavar="N[:SEED]",
                   help="also the seeded set: simA, simB, N random missions, a square, a zig-zag")
    e.add_argument("--grid", action="append", default=[], metavar="PARAM=V1,V2,...",
                   help="a service parameter and its values (or LO:HI:N); repeat for a product")
    e.add_argument("--paper", action="store_true",
                   help="base values: the paper's setting (100 Hz, profile paper, limits off, "
                        "reversing, yaw tolerance 1e-3) instead of the service's defaults")
    e.add_argument("--t-max", type=float, default=600.0, help="give up a run after this, s")
    add_plant_options(e)
    g = e.add_argument_group("execution")
    g.add_argument("--jobs", type=int, default=None,
                   help="worker processes (default: every core this process may use)")
    g.add_argument("--engine", choices=ENGINES, default="local",
                   help="local processes, or a Dask / Ray cluster (optional extras)")
    g.add_argument("--scheduler", "--address", dest="address", default=None, metavar="ADDRESS",
                   help="the Dask scheduler / Ray cluster address (default: a local one)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    out = e.add_argument_group("output")
    out.add_argument("--csv", metavar="FILE", help="one row per run")
    out.add_argument("--json", action="store_true", help="runs and summary as JSON")
    out.add_argument("--rows", action="store_true",
                     help=f"print every run even past {ROWS_LIMIT} runs")
    e.set_defaults(func=cmd_evaluate)
