"""Loop timing and odometry age: the real Service, in this process, against vfo-sim.

The Service runs here with WallClock and its real links (TCP to a vfo-sim process in real time
at --odom-rate R, UDP telemetry to a socket nobody reads fast), flying laps of a rectangle: a
mission long enough to keep the controller stepping throughout, restored from a state
directory, then armed and switched to AUTO through the methods the command server calls. Its
own LoopStats give the period error; time.process_time() of this process gives its CPU
(nothing else runs here meanwhile). Baseline: a naive loop in the same run against a fresh
simulator, `tick(); time.sleep(T)`, the same Service doing the same work per tick.

Period error = tick start - k-th deadline t0 + k T (for the naive loop this includes its drift:
it never looks at the clock). Overruns: the Service's Deadlines count; for the naive loop the
periods it lost against the nominal rate. At 100 Hz, the rate with targets, the figures are
the median of three runs, each with the bare clock loop beside it for the tail's yardstick; the
CPU share is the median of three more runs of the service alone (the bare loop, another 100 Hz
process, raises it; the other row shows by how much). Rows named "what-if" or "floor" are not the product: they measure a
proposed change (or the bare platform, in a separate run beside the service, with each
service overrun matched against the bare loop's stalls) to show what it would give.

The runs are in bench_loop_runs.py, the CPU breakdown and hot path in bench_loop_probes.py.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

from tools.bench_common import (
    BenchConfig,
    Result,
    Row,
    Target,
    at_most,
    median,
    processes,
)
from tools.bench_loop_probes import (
    breakdown,
    hot_path,
    median_parts,
)
from tools.bench_loop_runs import (
    LATE_S,
    RATES,
    READY,
    STALL_S,
    LoopRun,
    _naive_run,
    _rig,
    _run_for,
    _service_run,
    bare_clock_run,
    can_realtime,
    coinciding,
)
from vfo_rt.io import affinity

__all__ = ["LoopRun", "bare_clock_run", "bench_loop", "bench_odom_age", "coinciding", "main", "median_run"]


def _seconds(cfg: BenchConfig) -> float:
    """The 100 Hz runs with targets. 60 s: a p99.9 is then the 6th-latest of 6000 ticks, not the
    3rd of 3000, so one hiccup of the VM counts for less in the ratio to the bare loop."""
    return 1.0 if cfg.tiny else (3.0 if cfg.quick else 60.0)


def _side_seconds(cfg: BenchConfig) -> float:
    """The runs without a target (other rates, naive, what-ifs): shorter, so a full run takes
    about 10 minutes."""
    return 1.0 if cfg.tiny else (3.0 if cfg.quick else 10.0)


def _cpu_seconds(cfg: BenchConfig) -> float:
    """The 100 Hz runs the CPU share target is judged on (the service alone, median of 3)."""
    return 1.0 if cfg.tiny else (3.0 if cfg.quick else 20.0)


def bench_loop(cfg: BenchConfig) -> Result:
    res = Result()
    secs = _seconds(cfg)
    rates = (100.0,) if cfg.tiny else RATES
    svc100: LoopRun | None = None
    for rate in rates:
        # The targeted rate: the median of 3 runs (as the targets are stated); others: one run
        n_runs = 3 if rate == 100.0 and not (cfg.tiny or cfg.quick) else 1
        # at 100 Hz each run has the bare clock loop beside it (the tail's yardstick)
        side = secs if rate == 100.0 else _side_seconds(cfg)
        runs = [_service_run(rate, side, floor=rate == 100.0 and not cfg.tiny)
                for _ in range(n_runs)]
        svc = median_run(runs)
        # The CPU share of the targeted rate comes from runs of the service alone: the bare
        # loop beside the tail runs is an instrument, and it raises the service's CPU (paired
        # 10 s runs, 2026-12-23: 2.92 % alone, 3.45 % beside it, mean of 6).
        alone = [_service_run(rate, _cpu_seconds(cfg)) for _ in range(n_runs)] if (
            rate == 100.0 and not cfg.tiny) else runs
        cpu = median_run(alone).cpu_share
        nai = _naive_run(rate, _side_seconds(cfg))
        if rate == 100.0:
            svc100 = svc
        hz = f"loop {rate:g} Hz"
        tgt = rate == 100.0

        def t(limit_ms: float, text: str, on: bool = tgt) -> Target | None:
            return at_most(limit_ms * 1e-3, text) if on else None

        better = Target("<= 0.2 ms, <= baseline/2",
                        lambda v, b: v <= 0.2e-3 and b is not None and v <= 0.5 * b)
        res.rows += [
            Row(f"{hz} period error p50", svc.err_p50_s, "ms", nai.err_p50_s, "naive", scale=1e3),
            Row(f"{hz} period error p99", svc.err_p99_s, "ms", nai.err_p99_s, "naive",
                better if tgt else None, scale=1e3),
            Row(f"{hz} period error p99.9", svc.err_p999_s, "ms", nai.err_p999_s, "naive",
                scale=1e3),
            Row(f"{hz} period error max", svc.err_max_s, "ms", nai.err_max_s, "naive", scale=1e3),
            Row(f"{hz} overruns", svc.overruns, "", nai.overruns, "naive: lost periods",
                at_most(0, "0") if tgt else None),
            # Issue 17's "<= 3 % (now 3.7 %)" is judged as the ratio it meant, against the code
            # it was measured on, in alternating runs (tools.bench_ab, benchmark `ab`): that
            # code's own share moves by ~2x with the machine's hour (BENCHMARKS.md, round 9).
            Row(f"{hz} CPU share of one core", cpu, "%", nai.cpu_share, "naive", scale=100.0),
        ]
        if alone is not runs:
            res.rows.append(Row(f"{hz} CPU share beside the bare clock loop (the tail runs)",
                                svc.cpu_share, "%", cpu, "alone", scale=100.0))
            res.notes.append(
                f"{hz} CPU share, median of {len(alone)} runs of {_cpu_seconds(cfg):g} s alone: "
                + ", ".join(f"{r.cpu_share * 100:.2f}" for r in alone) + " %; beside the bare "
                "clock loop (the tail runs): " + ", ".join(f"{r.cpu_share * 100:.2f}" for r in runs)
                + " %")
        if tgt and all(r.floor is not None for r in runs):
            ratios = [r.err_p999_s / r.floor.err_p999_s for r in runs  # type: ignore[union-attr]
                      if r.floor.err_p999_s > 0]  # type: ignore[union-attr]
            bare = median_run([r.floor for r in runs if r.floor is not None])
            res.rows += [
                Row(f"{hz} period error p99.9 vs the bare clock loop beside it (median of "
                    f"{len(runs)} runs' ratios)", median(ratios) if ratios else math.nan, "x",
                    bare.err_p999_s * 1e3, "bare loop p99.9, ms", at_most(1.5, "<= 1.5x")),
                Row("floor: bare clock loop 100 Hz period error p99 (beside the service)",
                    bare.err_p99_s, "ms", svc.err_p99_s, "service", scale=1e3),
                Row("floor: bare clock loop 100 Hz period error p99.9 (beside the service)",
                    bare.err_p999_s, "ms", svc.err_p999_s, "service", scale=1e3),
                *(Row(f"floor: 100 Hz ticks late > {lim * 1e3:g} ms, service (all runs)",
                      sum(r.late_counts[i] for r in runs), "", sum(
                          r.floor.late_counts[i] for r in runs),  # type: ignore[union-attr]
                      "bare loop beside it") for i, lim in enumerate(LATE_S)),
                Row("floor: service overruns during a stall the bare loop saw too",
                    sum(coinciding(r.late, r.floor.late, 0.01)  # type: ignore[union-attr]
                        for r in runs), "", svc.overruns, "all its overruns"),
            ]
            res.notes.append(
                f"{hz} beside the bare clock loop (tools.bench_loop.bare_clock_run: "
                "the service's wall-clock loop with nothing to do, another process), per run: service "
                "p99.9 / bare p99.9 ms: " + "; ".join(
                    f"{r.err_p999_s * 1e3:.3f} / {r.floor.err_p999_s * 1e3:.3f}"  # type: ignore[union-attr]
                    for r in runs) + "; bare loop stalls >= "
                f"{STALL_S * 1e3:g} ms: " + _late([e for r in runs for e in r.floor.late])  # type: ignore[union-attr]
                + f"; bare loop CPU {bare.cpu_share * 100:.2f} %")
        if n_runs > 1:
            res.notes.append(
                f"{hz}: median of {n_runs} runs of {secs:g} s, overruns summed over them; per run "
                "p99 / p99.9 / max ms, overruns: " + "; ".join(
                    f"{r.err_p99_s * 1e3:.3f} / {r.err_p999_s * 1e3:.3f} / "
                    f"{r.err_max_s * 1e3:.2f}, {r.overruns}" for r in runs))
        res.notes.append(
            f"{hz}: {svc.ticks} ticks in {svc.seconds:.1f} s, tick p50 {svc.tick_p50_s * 1e3:.3f}"
            f" ms p99 {svc.tick_p99_s * 1e3:.3f} ms, driving={svc.driving}; naive: achieved "
            f"{nai.ticks / nai.seconds:.1f} Hz, interval |dt-T| p99 {nai.interval_p99_s * 1e3:.3f}"
            f" ms, tick p50 {nai.tick_p50_s * 1e3:.3f} ms")
    if svc100 is not None:
        res.notes.append(
            f"loop 100 Hz: overruns (monotonic s, ms late): {_late(svc100.late)}; hypervisor "
            f"steal during the run {svc100.steal_s * 1e3:.0f} ms (all CPUs)")
    if not cfg.tiny:
        assert svc100 is not None
        if can_realtime():
            rt = _service_run(100.0, _side_seconds(cfg), fifo=True)
            res.rows += [
                Row("what-if: loop 100 Hz period error p99, SCHED_FIFO", rt.err_p99_s, "ms",
                    svc100.err_p99_s, "as is", scale=1e3),
                Row("what-if: loop 100 Hz period error p99.9, SCHED_FIFO", rt.err_p999_s, "ms",
                    svc100.err_p999_s, "as is", scale=1e3),
            ]
            res.notes.append(
                f"what-if SCHED_FIFO 10 (service loop only) at 100 Hz: err p99 "
                f"{rt.err_p99_s * 1e3:.4f} ms p99.9 {rt.err_p999_s * 1e3:.4f} ms max "
                f"{rt.err_max_s * 1e3:.3f} ms, overruns {rt.overruns}, CPU {rt.cpu_share * 100:.2f} %")
        else:
            res.notes.append("what-if SCHED_FIFO skipped: no permission to set it")
        if len(affinity.allowed_cpus() or ()) > 1:
            n_iso = 1
            for placement, label, text in (
                    ("own", "own CPU (--cpus)", "service on its own CPU, vfo-sim on the other"),
                    ("shared", "one CPU with the simulator", "service and vfo-sim on one CPU")):
                iso = median_run([_service_run(100.0, _side_seconds(cfg), placement=placement)
                                  for _ in range(n_iso)])
                res.rows += [
                    Row(f"what-if: loop 100 Hz period error p99, {label}", iso.err_p99_s, "ms",
                        svc100.err_p99_s, "as is", scale=1e3),
                    Row(f"what-if: loop 100 Hz period error p99.9, {label}", iso.err_p999_s,
                        "ms", svc100.err_p999_s, "as is", scale=1e3),
                ]
                res.notes.append(
                    f"what-if {text} (median of {n_iso}) at 100 Hz: err p99 "
                    f"{iso.err_p99_s * 1e3:.4f} ms p99.9 {iso.err_p999_s * 1e3:.4f} ms max "
                    f"{iso.err_max_s * 1e3:.3f} ms, overruns {iso.overruns}, CPU "
                    f"{iso.cpu_share * 100:.2f} %, steal {iso.steal_s * 1e3:.0f} ms")
        for k, v in hot_path().items():
            res.rows.append(Row(f"hot path per tick: {k}", v, "us CPU"))
        # Three split runs, their per-part medians (one in --quick): "beyond" is a difference
        # of cold figures from 250 ticks each, as noisy as any single run on this VM.
        splits = [breakdown(100.0, 2.0 if cfg.quick else 5.0, profile=i == 0)
                  for i in range(1 if cfg.quick else 3)]
        prof = splits[0][1]
        jobs = median_parts([split for split, _ in splits])
        beyond = "control job beyond the controller step and the setpoint's build/encode/send"
        if len(splits) > 1:
            res.notes.append(f"loop 100 Hz {beyond}, per split run: " + ", ".join(
                f"{split[beyond]:.1f}" for split, _ in splits) + " us (the row: their median)")
        res.rows += [
            Row("loop 100 Hz CPU per tick (thread_time split runs)", jobs["all"], "us"),
            Row("loop 100 Hz control job, CPU per tick", jobs["tick: job control"], "us"),
            Row(f"loop 100 Hz {beyond}", jobs[beyond], "us",
                target=at_most(20.0, "<= 20 us")),
        ]
        parts = ", ".join(f"{k} {v:.1f}" for k, v in jobs.items() if v >= 0.05)
        res.notes.append(f"loop 100 Hz CPU per tick, us (thread_time around each part, median of"
                         f" {len(splits)} split runs): {parts}")
        res.notes.append(f"loop 100 Hz per tick, CPU (cProfile, inflated ~3x): {prof}")
    return res


def median_run(runs: list[LoopRun]) -> LoopRun:
    """Per-figure medians of repeated runs; overruns, overrun times and steal are summed."""
    if len(runs) == 1:
        return runs[0]

    def med(name: str) -> float:
        v = sorted(getattr(r, name) for r in runs)
        return v[len(v) // 2]

    r0 = runs[0]
    return LoopRun(r0.rate_hz, med("seconds"), int(med("ticks")), med("err_p50_s"),
                   med("err_p99_s"), med("err_p999_s"), med("err_max_s"), med("tick_p50_s"),
                   med("tick_p99_s"), sum(r.overruns for r in runs), med("cpu_share"),
                   all(r.driving for r in runs), late=[e for r in runs for e in r.late],
                   steal_s=sum(r.steal_s for r in runs))


def _late(events: list[tuple[float, float]], most: int = 12) -> str:
    """The first `most` events (a stalled machine can give hundreds), and how many more."""
    text = ", ".join(f"{t:.2f} s {x * 1e3:.1f} ms late" for t, x in events[:most]) or "none"
    return text + (f" and {len(events) - most} more (worst {max(x for _t, x in events) * 1e3:.1f}"
                   " ms)" if len(events) > most else "")


def _pct(values: list[float], p: float) -> float:
    if not values:
        return math.nan
    v = sorted(values)
    return v[min(len(v) - 1, max(0, math.ceil(p / 100.0 * len(v)) - 1))]


# --- odometry age ---------------------------------------------------------------------------
def has_phase_lock() -> bool:
    from vfo_rt.service.service import ServiceConfig

    return "phase_lock" in ServiceConfig.__dataclass_fields__


def _age_session(rate_hz: float, seconds: float, phase_lock: bool | None) -> list[float]:
    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, rate_hz, Path(tmp), phase_lock=phase_lock)
        try:
            _run_for(svc, 3.0)  # time for a phase lock to settle
            svc.odom_age.clear()
            _run_for(svc, seconds)
            return list(svc.odom_age)
        finally:
            svc.close()
            sink.close()


def bench_odom_age(cfg: BenchConfig) -> Result:
    """Pooled over several sessions: the phase between the firmware's samples and the loop's
    ticks is set anew by each connection, so one session shows one phase only. Baseline: the
    same loop with its phase lock off (ServiceConfig.phase_lock=False, --no-phase-lock)."""
    rate = 50.0
    sessions, secs = (1, 1.0) if cfg.tiny else ((2, 3.0) if cfg.quick else (4, 10.0))
    lockable = has_phase_lock()
    default: list[float] = []
    unlocked: list[float] = []
    per_session = []
    for _ in range(sessions):
        a = _age_session(rate, secs, None)
        b = _age_session(rate, secs, False) if lockable else []
        default += a
        unlocked += b
        per_session.append(f"{_pct(a, 50) * 1e3:.2f}/{_pct(b, 50) * 1e3:.2f}")
    base = "phase lock off" if lockable else ""
    res = Result([
        Row("odometry age at use p50 (50 Hz)", _pct(default, 50), "ms",
            _pct(unlocked, 50) if lockable else None, base, scale=1e3),
        Row("odometry age at use p99 (50 Hz)", _pct(default, 99), "ms",
            _pct(unlocked, 99) if lockable else None, base, at_most(2e-3, "< 2 ms"), scale=1e3),
    ])
    res.notes.append(
        f"odometry age: {sessions} fresh connections x {secs:g} s per variant, "
        f"{len(default)} samples; p50 ms per session (default/phase lock off): "
        f"{', '.join(per_session)}; max {max(default, default=math.nan) * 1e3:.2f} ms")
    if not lockable:
        res.notes.append("odometry age: this service has no phase_lock option; no baseline")
    return res


def _stdin_open() -> bool:
    """Until the parent closes our stdin (EOF, or none to read from)."""
    import select

    try:
        readable, _, _ = select.select([sys.stdin], [], [], 0.0)
        return not readable or bool(sys.stdin.readline())
    except (OSError, ValueError):
        return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_loop")
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("floor", help="run the bare clock loop; print its figures as JSON")
    f.add_argument("rate_hz", type=float)
    f.add_argument("seconds", type=float)
    f.add_argument("--linger", action="store_true",
                   help="after the timed ticks, tick on until stdin is closed (then print)")
    a = ap.parse_args(argv)
    run = bare_clock_run(a.rate_hz, a.seconds, on_start=lambda: print(READY, flush=True),
                         linger=_stdin_open if a.linger else None)
    print(json.dumps({k: v for k, v in asdict(run).items() if k != "floor"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
