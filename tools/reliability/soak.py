"""The soak scenario: a long drive watching tick times, memory and CPU, and the loop-statistics
parsing it uses.
"""

from __future__ import annotations

import re
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from tools.reliability.missions import sima
from tools.reliability.rig import (
    LOOP_STATS_MSG_ID,
    START,
    Checks,
    ScenarioResult,
    _prepare_drive,
    _start_auto,
    cpu_s,
    log,
    rss_kb,
    trial_gcs,
    trial_harness,
)
from vfo_rt.mavlink import modes
from vfo_rt.testing import (
    GroundStation,
    start_service,
    start_sim,
)

# ---- scenario 8: soak -----------------------------------------------------------------------
# "tick p50 0.07 ms p99 0.7 ms max 7 ms" (log line) or "tick p99 0.22ms" (STATUSTEXT)
_TICK_RX = re.compile(r"tick(?: p50 [\d.]+ ?(?:ms|us|s))? p99 ([\d.]+) ?(ms|us|s)")
_UNIT = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


def parse_loop_stats(text: str) -> dict[str, float] | None:
    """The tick-time p99 (s) from a loop statistics text (the service's log line or its
    loop-stats STATUSTEXT), None if there is none."""
    m = _TICK_RX.search(text)
    if m is None:
        return None
    return {"tick_p99_s": float(m.group(1)) * _UNIT[m.group(2)]}


def _request_loop_stats(gcs: GroundStation) -> str | None:
    """MAV_CMD_REQUEST_MESSAGE(253): the loop-statistics STATUSTEXT, if the service has it."""
    since = time.monotonic()
    ack = gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, LOOP_STATS_MSG_ID, tries=1)
    if ack is None or ack.result != mav.MAV_RESULT_ACCEPTED:
        return None
    gcs.idle(0.3)
    texts = [t for ts, t in gcs.texts if ts >= since and re.search(r"(?i)loop|tick", t)]
    return " | ".join(texts) if texts else None


def soak(
    ticks: int = 1_000_000,
    *,
    rss_limit_mb: float = 5.0,
    rate_hz: int = 50,
    warmup_ticks: int | None = None,
) -> ScenarioResult:
    """Lockstep for `ticks` control ticks with telemetry on and SimA re-run in a loop: the
    service's RSS must grow < rss_limit_mb after warm-up and its tick rate stay flat."""
    t0 = time.monotonic()
    checks = Checks()
    period_ms = round(1000 / rate_hz)
    warm = warmup_ticks if warmup_ticks is not None else min(100_000, max(2_000, ticks // 10))
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--lockstep", "--start", START, "--odom-rate", str(rate_hz))
        svc, gport = start_service(
            rig, port, "--clock", "vehicle", "--rate-hz", str(rate_hz), "--no-state"
        )
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if not (_prepare_drive(gcs, sima(), checks) and _start_auto(gcs, checks)):
            return ScenarioResult("soak", [checks.trial()], time.monotonic() - t0)
        rss: list[tuple[int, int]] = []  # (tick, kB)
        cpu: list[tuple[int, float]] = []  # (tick, service CPU s): per-tick cost, load-proof
        rate: list[tuple[float, int]] = []  # (wall, tick)
        stats_start = stats_end = None
        last_check = 0.0
        sample_s = 1.0 if ticks >= 200_000 else 0.25  # RSS / CPU sampling period
        budget_s = 120.0 + ticks / 300.0  # far above the expected duration
        deadline = time.monotonic() + budget_s
        tick0: int | None = None  # the soak counts ticks from AUTO on
        tick = 0
        runs = seen = 0
        while tick < ticks and time.monotonic() < deadline:
            m = gcs.recv(["LOCAL_POSITION_NED"], 2.0)
            # completions from the ground station's log: other waits may have read them
            done = sum(1 for _, t in gcs.texts[seen:] if t.startswith("Mission complete"))
            seen = len(gcs.texts)
            if done:
                runs += done
                gcs.set_mode(modes.AUTO)  # again, from way-point 1
            if m is None:
                if svc.poll() is not None:
                    break
                continue
            if tick0 is None:
                tick0 = m.time_boot_ms // period_ms
            tick = m.time_boot_ms // period_ms - tick0
            now = time.monotonic()
            rate.append((now, tick))
            if tick >= warm and now - last_check >= sample_s:
                last_check = now
                kb, c = rss_kb(svc.pid), cpu_s(svc.pid)
                if kb is not None:
                    rss.append((tick, kb))
                if c is not None:
                    cpu.append((tick, c))
                if stats_start is None:
                    stats_start = _request_loop_stats(gcs) or ""
        if tick >= ticks:
            stats_end = _request_loop_stats(gcs) or ""
            kb = rss_kb(svc.pid)
            if kb is not None:
                rss.append((tick, kb))
        wall = time.monotonic() - t0
        checks.info["ticks"] = tick
        checks.info["mission_runs"] = runs
        checks.need(tick >= ticks, f"only {tick} of {ticks} ticks in {wall:.0f} s")
        checks.need(svc.poll() is None, "service died")
        checks.need(runs >= 1, "no mission completed during the soak")
        if checks.need(len(rss) >= 2, "too few RSS samples"):
            growth = (rss[-1][1] - rss[0][1]) / 1024
            checks.info["rss_mb"] = [round(rss[0][1] / 1024, 1), round(rss[-1][1] / 1024, 1)]
            checks.info["rss_growth_mb"] = round(growth, 2)
            checks.need(growth < rss_limit_mb, f"RSS grew {growth:.2f} MB after warm-up")
        after = [(w, t) for w, t in rate if t >= warm]
        if checks.need(len(after) >= 20, "too few tick samples"):
            k = max(2, len(after) // 5)
            first, last = after[:k], after[-k:]
            r1 = (first[-1][1] - first[0][1]) / max(first[-1][0] - first[0][0], 1e-9)
            r2 = (last[-1][1] - last[0][1]) / max(last[-1][0] - last[0][0], 1e-9)
            checks.info["ticks_per_s"] = [round(r1), round(r2)]
            # the whole course, in tenths: a trend shows as a steady fall, load as scatter
            n = len(after)
            tenths = [
                after[n * j // 10 : max(n * (j + 1) // 10, n * j // 10 + 2)] for j in range(10)
            ]
            checks.info["ticks_per_s_tenths"] = [
                round((w[-1][1] - w[0][1]) / max(w[-1][0] - w[0][0], 1e-9))
                for w in tenths
                if len(w) >= 2
            ]
            checks.need(r2 >= 0.5 * r1, f"tick rate fell from {r1:.0f}/s to {r2:.0f}/s")
        if len(cpu) >= 10:
            k = max(2, len(cpu) // 5)
            c1 = (cpu[k - 1][1] - cpu[0][1]) / max(cpu[k - 1][0] - cpu[0][0], 1)
            c2 = (cpu[-1][1] - cpu[-k][1]) / max(cpu[-1][0] - cpu[-k][0], 1)
            checks.info["cpu_us_per_tick"] = [round(c1 * 1e6, 1), round(c2 * 1e6, 1)]
            checks.need(
                c2 <= 2 * c1 + 20e-6, f"CPU per tick grew {c1 * 1e6:.0f} -> {c2 * 1e6:.0f} us"
            )
        # The service's own tick-time statistics: the STATUSTEXT on request if it has one,
        # else its 10 s log line.
        reports = [s for line in rig.output(svc).splitlines() if (s := parse_loop_stats(line))]
        s1 = parse_loop_stats(stats_start or "")
        s2 = parse_loop_stats(stats_end or "")
        source = "STATUSTEXT"
        if (s1 is None or s2 is None) and len(reports) >= 2:
            s1, s2, source = reports[min(1, len(reports) - 2)], reports[-1], "log"
        checks.info["loop_stats_text"] = [stats_start, stats_end]
        if s1 is not None and s2 is not None:
            checks.info["tick_p99_ms"] = [
                round(s1["tick_p99_s"] * 1e3, 3),
                round(s2["tick_p99_s"] * 1e3, 3),
                source,
            ]
            checks.need(
                s2["tick_p99_s"] <= 2 * s1["tick_p99_s"] + 5e-4,
                f"tick p99 grew {s1['tick_p99_s'] * 1e3:.3f} -> {s2['tick_p99_s'] * 1e3:.3f} ms",
            )
        if checks.live:
            checks.info["service_log"] = rig.tail(svc)
    tr = checks.trial()
    log(f"soak: {tr.outcome} {tr.problems} {tr.info}")
    i = tr.info
    notes = [
        f"{i.get('ticks')} ticks in {time.monotonic() - t0:.0f} s",
        f"RSS {i.get('rss_mb')} MB",
        f"ticks/s {i.get('ticks_per_s')}",
        f"CPU/tick {i.get('cpu_us_per_tick')} us",
        f"tick p99 {i.get('tick_p99_ms')} ms",
    ]
    return ScenarioResult("soak", [tr], time.monotonic() - t0, notes)


