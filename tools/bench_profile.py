"""Run a module under cProfile with a CPU-time clock, for the benchmarks' process profiles.

    python -m tools.bench_profile OUT.prof -m MODULE [ARGS...]

CPU time, not wall time: a process waiting in select() for its peer costs nothing here, so the
profile says where the CPU goes. Profiling starts at the first SIGUSR1 and stops at the second
(so start-up and idle phases stay out); the stats are written when the module returns or exits
(the simulator and the service both end cleanly on SIGTERM).
"""

from __future__ import annotations

import cProfile
import pstats
import runpy
import signal
import sys
import time

# (category, fragments of "file:function"); first match wins. A function matching none (a
# builtin, pymavlink's CRC or message constructors, ...) is charged to its callers instead, in
# proportion to the time each call edge took, so "decode" includes the CRC and struct work a
# decode does, and "encode" the same for a pack.
CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("MAVLink decode", ("ardupilotmega.py:decode", "parse_char", "parse_buffer", "buf_len",
                        "ardupilotmega.py:__callbacks")),
    ("MAVLink encode", ("ardupilotmega.py:_pack", "ardupilotmega.py:pack",
                        "ardupilotmega.py:send")),
    ("syscalls: socket I/O", ("of '_socket.socket'", "select.select", "select.epoll",
                              "'poll' of 'select", "time.sleep")),
    ("controller maths", ("vfo_rt/core/controller.py", "vfo_rt/core/planner.py")),
    ("links (vfo_rt/io/links.py)", ("vfo_rt/io/links.py",)),
    ("clock wait/spin (vfo_rt/io/clock.py)", ("vfo_rt/io/clock.py",)),
    ("service logic (vfo_rt)", ("vfo_rt/",)),
    ("simulator logic (firmware_sim)", ("firmware_sim/",)),
)


def _own_category(file: str, fn: str) -> str | None:
    label = f"{file}:{fn}"
    for cat, keys in CATEGORIES:
        if any(k in label for k in keys):
            return cat
    return None


def categorise(stats: pstats.Stats) -> tuple[float, dict[str, float]]:
    """(total own time, own time per category) of a profile; see CATEGORIES."""
    table = stats.stats  # type: ignore[attr-defined]
    memo: dict[tuple, dict[str, float]] = {}

    def share(key: tuple, depth: int = 0) -> dict[str, float]:
        """How one second of `key`'s own time splits over the categories."""
        if key in memo:
            return memo[key]
        own = _own_category(key[0], key[2])
        callers = table[key][4] if key in table else {}
        if own is not None or not callers or depth > 20:
            out = {own or "other": 1.0}
        else:
            memo[key] = {"other": 1.0}  # cycle guard
            weights = {c: v[2] + v[3] for c, v in callers.items()}
            tot = sum(weights.values()) or 1.0
            out = {}
            for c, w in weights.items():
                for cat, f in share(c, depth + 1).items():
                    out[cat] = out.get(cat, 0.0) + f * w / tot
        memo[key] = out
        return out

    total = 0.0
    cats: dict[str, float] = {}
    for key, (_cc, _nc, tt, _ct, _callers) in table.items():
        total += tt
        for cat, f in share(key).items():
            cats[cat] = cats.get(cat, 0.0) + tt * f
    return total, cats


def describe(stats: pstats.Stats, per: float = 1.0, unit: str = "") -> str:
    """'category share (amount)' for each category, largest first; amount = own time / per."""
    total, cats = categorise(stats)
    total = total or 1.0
    parts = []
    for cat, t in sorted(cats.items(), key=lambda kv: -kv[1]):
        amount = f" {t / per * 1e6:.0f} {unit}" if unit else ""
        parts.append(f"{cat} {t / total * 100:.0f}%{amount}")
    return ", ".join(parts)


def main() -> None:
    if len(sys.argv) < 4 or sys.argv[2] != "-m":
        sys.exit(__doc__)
    out, module = sys.argv[1], sys.argv[3]
    sys.argv = [module, *sys.argv[4:]]
    prof = cProfile.Profile(time.process_time)
    signals = 0

    def toggle(_sig: int, _frame: object) -> None:
        nonlocal signals
        signals += 1
        if signals == 1:
            prof.enable()
        elif signals == 2:
            prof.disable()

    signal.signal(signal.SIGUSR1, toggle)
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit:
        pass
    finally:
        prof.disable()
        prof.dump_stats(out)


if __name__ == "__main__":
    main()
