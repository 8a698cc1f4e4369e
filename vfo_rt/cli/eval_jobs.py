"""The runs of `vfo-rt evaluate` and the engines that execute them.

A run is a pure function of (mission, parameter values, plant options, seed) with the seed
derived from the run's key, so any engine, any worker count and any batching give the same
rows. Runs travel in batches (one task is many runs: the per-task overhead of a process
pool, Dask or Ray is paid once per batch); the rows are put back in run order at the end.
Dask and Ray are optional extras, imported only when asked for.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import sys
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

from vfo_rt.cli.sim_plant import add_plant_options, make_plant
from vfo_rt.core.evaluation import run_metrics
from vfo_rt.core.planner import VfoInputError
from vfo_rt.core.sim import simulate  # the compiled simulator when it is built
from vfo_rt.mavlink.mission_plan import prepare_mission
from vfo_rt.mavlink.params import Value
from vfo_rt.mission.items import MissionItem
from vfo_rt.mission.route import RouteError

ENGINES = ("local", "dask", "ray")
METRIC_KEYS = (
    "complete", "all_within_eps", "duration_s", "end_time_s", "path_length_m",
    "polyline_length_m", "path_ratio", "max_dev_m", "max_dev_x_m", "max_dev_y_m", "max_dev_t_s",
    "max_dev_segment", "max_abs_u1_radps", "max_abs_u2_mps", "final_position_error_m",
    "final_orientation_error_rad",
)  # fmt: skip


# The plant options of `vfo-rt simulate` (sim_plant) a run takes; its seed comes from the run.
PLANT_KEYS = ("plant", "plant_track_width", "wheel_radius", "plant_wheel_max", "wheel_tau",
              "accel_max", "wheel_saturation", "noise_pos", "noise_yaw", "odom_delay",
              "odom_drop")


def plant_defaults(**changes: Any) -> dict[str, Any]:
    """The plant options' defaults (the ideal unicycle, a perfect sensor), with `changes`."""
    p = argparse.ArgumentParser(add_help=False)
    add_plant_options(p)
    ns = p.parse_args([])
    return {**{k: getattr(ns, k) for k in PLANT_KEYS}, **changes}


@dataclass(frozen=True, slots=True)
class Run:
    index: int  # the row's place: mission order x grid order
    mission: str
    grid: tuple[tuple[str, Value], ...]  # this run's grid values, in --grid order
    seed: int


def run_seed(base_seed: int, mission: str, grid: Sequence[tuple[str, Value]]) -> int:
    """The sensor's seed of a run: from its key (mission, grid values), never its worker."""
    key = f"{base_seed}|{mission}|" + ",".join(f"{n}={v!r}" for n, v in grid)
    return zlib.crc32(key.encode("utf-8"))


def start_pose(items: Sequence[MissionItem]) -> tuple[float, float, float]:
    """As `vfo-rt simulate`: the home row's position, heading 0 (the origin for a global one)."""
    home = items[0] if items else None
    return (0.0, home.x, home.y) if home is not None and not home.is_global else (0.0, 0.0, 0.0)


def run_one(items: Sequence[MissionItem], values: Mapping[str, Value],
            plant_opts: Mapping[str, Any], seed: int, t_max_s: float) -> dict[str, Any]:
    """One run's metrics (METRIC_KEYS) and `error` ("" or the refusal)."""
    start = start_pose(items)
    try:
        prep = prepare_mission(items, values, None, start, predict=False)
        if prep.route.plan is None:
            raise RouteError(None, 0, "the mission has no way-points")
        plant, sensor = make_plant(argparse.Namespace(**{**plant_opts, "seed": seed}), start)
    except (RouteError, VfoInputError, ValueError) as exc:
        text = exc.refusal if isinstance(exc, RouteError) else str(exc)
        return {"error": text, **{k: (False if k in ("complete", "all_within_eps") else math.nan)
                                  for k in METRIC_KEYS}}
    plan = prep.route.plan
    assert plan is not None
    res = simulate(plan, prep.config, start_pose=prep.start_pose, rate_hz=prep.rate_hz,
                   t_max_s=t_max_s, plant=plant, sensor=sensor, record_path=True)
    m = run_metrics(plan, (start[1], start[2]), res)
    ratio = m.path_length_m / m.polyline_length_m if m.polyline_length_m > 0 else math.nan
    return {"error": "", "complete": m.complete, "all_within_eps": m.all_within_eps,
            "duration_s": m.duration_s, "end_time_s": m.end_time_s,
            "path_length_m": m.path_length_m, "polyline_length_m": m.polyline_length_m,
            "path_ratio": ratio, "max_dev_m": m.max_dev_m, "max_dev_x_m": m.max_dev_xy_m[0],
            "max_dev_y_m": m.max_dev_xy_m[1], "max_dev_t_s": m.max_dev_t_s,
            "max_dev_segment": m.max_dev_segment, "max_abs_u1_radps": m.max_abs_u1_radps,
            "max_abs_u2_mps": m.max_abs_u2_mps,
            "final_position_error_m": m.final_position_error_m,
            "final_orientation_error_rad": m.final_orientation_error_rad}


@dataclass(frozen=True)
class Batch:
    """One task: some runs and only the missions they need (small, pickled to the worker)."""

    missions: dict[str, tuple[MissionItem, ...]]
    base_values: dict[str, Value]
    plant_opts: dict[str, Any]
    t_max_s: float
    runs: tuple[Run, ...]


def run_batch(batch: Batch) -> list[tuple[int, dict[str, Any]]]:
    out = []
    for r in batch.runs:
        values = {**batch.base_values, **dict(r.grid)}
        row = run_one(batch.missions[r.mission], values, batch.plant_opts, r.seed, batch.t_max_s)
        out.append((r.index, {"mission": r.mission, **dict(r.grid), "seed": r.seed, **row}))
    return out


def make_batches(runs: Sequence[Run], missions: Mapping[str, Sequence[MissionItem]],
                 base_values: Mapping[str, Value], plant_opts: Mapping[str, Any],
                 t_max_s: float, workers: int, size: int | None = None) -> list[Batch]:
    # About 16 batches per worker (runs differ in length: the last batches must be short for
    # the workers to finish together) and at most 64 runs each (the progress bar moves).
    if size is None:
        size = max(1, min(64, math.ceil(len(runs) / (16 * max(workers, 1)))))
    out = []
    for k in range(0, len(runs), size):
        chunk = tuple(runs[k:k + size])
        need = {r.mission: tuple(missions[r.mission]) for r in chunk}
        out.append(Batch(need, dict(base_values), dict(plant_opts), t_max_s, chunk))
    return out


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class EngineMissing(RuntimeError):
    """An optional engine that is not installed."""


def _progress(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="run", file=sys.stderr, disable=not enabled, smoothing=0.1)


def _local(batches: list[Batch], workers: int, tick: Callable[[int], None]
           ) -> Iterator[list[tuple[int, dict[str, Any]]]]:
    if workers <= 1:
        for b in batches:
            rows = run_batch(b)
            tick(len(rows))
            yield rows
        return
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        pending = {pool.submit(run_batch, b) for b in batches}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                rows = f.result()
                tick(len(rows))
                yield rows


def _dask(batches: list[Batch], workers: int, address: str | None, tick: Callable[[int], None]
          ) -> Iterator[list[tuple[int, dict[str, Any]]]]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise EngineMissing("--engine dask needs dask.distributed: pip install 'vfo-rt[dask]'"
                            ) from exc
    cluster = None
    if address is None:  # a cluster of local processes, on loopback, for this run only
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None)
    client = Client(cluster if cluster is not None else address)
    try:
        futures = [client.submit(run_batch, b, pure=False) for b in batches]
        for f in as_completed(futures):
            rows = f.result()
            tick(len(rows))
            yield rows
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _ray(batches: list[Batch], workers: int, address: str | None, tick: Callable[[int], None]
         ) -> Iterator[list[tuple[int, dict[str, Any]]]]:
    try:
        import ray
    except ImportError as exc:
        raise EngineMissing("--engine ray needs ray: pip install 'vfo-rt[ray]'") from exc
    if address is None:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(run_batch)
        refs = [task.remote(b) for b in batches]
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            for rows in ray.get(done):
                tick(len(rows))
                yield rows
    finally:
        ray.shutdown()


def execute(runs: Sequence[Run], missions: Mapping[str, Sequence[MissionItem]],
            base_values: Mapping[str, Value], plant_opts: Mapping[str, Any], t_max_s: float,
            engine: str = "local", workers: int | None = None, address: str | None = None,
            progress: bool = False, batch_size: int | None = None) -> list[dict[str, Any]]:
    """Every run's row, in run order, whichever engine ran it (and whatever the batches)."""
    n = workers or default_workers()
    batches = make_batches(runs, missions, base_values, plant_opts, t_max_s, n, batch_size)
    rows: dict[int, dict[str, Any]] = {}
    with _progress(len(runs), progress) as bar:
        if engine == "local":
            parts = _local(batches, n, bar.update)
        elif engine == "dask":
            parts = _dask(batches, n, address, bar.update)
        elif engine == "ray":
            parts = _ray(batches, n, address, bar.update)
        else:
            raise ValueError(f"unknown engine {engine!r}; engines: {', '.join(ENGINES)}")
        for part in parts:
            rows.update(part)
    return [rows[r.index] for r in runs]
