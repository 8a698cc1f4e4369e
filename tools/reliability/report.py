"""The reliability report: which scenarios run at which size, the table, and the command line
(`python -m tools.reliability`).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

from tools.reliability.driving import (
    gcs_lost,
    odom_faults,
    vehicle_cut,
)
from tools.reliability.restarts import (
    sigkill_restart,
    sim_restart,
    state_store,
)
from tools.reliability.rig import (
    CLEAN,
    ScenarioResult,
    Trial,
    log,
)
from tools.reliability.soak import soak
from tools.reliability.uploads import (
    two_gcs,
    upload_loss,
)

DESCRIPTION = "Reliability scenarios for the vfo-rt service, end to end over loopback."


# ---- the report -----------------------------------------------------------------------------
DEFAULT_TRIALS = {
    "upload_loss": 100,
    "odom_faults": 3,
    "vehicle_cut": 3,
    "gcs_lost": 3,
    "sigkill_restart": 3,
    "state_store": 100,  # kills; the byte offsets come on top
    "sim_restart": 3,
    "two_gcs": 5,
}
SCENARIOS = [*DEFAULT_TRIALS, "soak"]
_SCENARIO_FNS: dict[str, Callable[[int], ScenarioResult]] = {
    "upload_loss": upload_loss,
    "odom_faults": odom_faults,
    "vehicle_cut": vehicle_cut,
    "gcs_lost": gcs_lost,
    "sigkill_restart": sigkill_restart,
    "sim_restart": sim_restart,
    "two_gcs": two_gcs,
}


def run(name: str, trials: int | None, soak_ticks: int) -> ScenarioResult:
    n = trials if trials is not None else DEFAULT_TRIALS.get(name, 1)
    if name == "soak":
        return soak(soak_ticks)
    if name == "state_store":
        return state_store(kills=n)
    fn: Callable[[int], ScenarioResult] = _SCENARIO_FNS[name]
    return fn(n)


def format_table(results: Sequence[ScenarioResult]) -> str:
    head = ("scenario", "trials", "successes", "clean failures", "corruptions", "time", "notes")
    rows = [head]
    for r in results:
        rows.append(
            (
                r.name,
                str(len(r.trials)),
                str(r.successes),
                str(r.clean_failures),
                str(r.corruptions),
                f"{r.seconds:.0f} s",
                "; ".join(r.notes),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(head) - 1)]
    lines = []
    for k, row in enumerate(rows):
        cells = [
            c.rjust(w) if 0 < i < len(widths) else c.ljust(w)
            for i, (c, w) in enumerate(zip(row, widths))
        ]
        lines.append("  ".join([*cells, row[-1]]).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths) + "  -----")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.reliability", description=DESCRIPTION
    )
    ap.add_argument(
        "--trials",
        type=int,
        default=None,
        help="trials per scenario (default: upload_loss 100, state_store 100 kills, "
        "two_gcs 5, the others 3)",
    )
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(SCENARIOS)}")
    ap.add_argument("--soak-ticks", type=int, default=1_000_000, help="soak length (1e6)")
    args = ap.parse_args(argv)
    names = SCENARIOS
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in SCENARIOS]
        if unknown:
            ap.error(f"unknown scenario(s) {unknown}; known: {','.join(SCENARIOS)}")
    if args.trials is not None and args.trials < 1:
        ap.error("--trials must be >= 1")
    results = []
    for name in names:
        log(f"== {name}")
        try:
            res = run(name, args.trials, args.soak_ticks)
        except Exception as exc:  # noqa: BLE001 - a broken rig is reported, not fatal
            res = ScenarioResult(
                name, [Trial(CLEAN, [f"scenario crashed: {exc!r}"])], 0.0, [f"crashed: {exc!r}"]
            )
        for p in res.problems:
            log(f"   {name}: {p}")
        results.append(res)
    print(format_table(results), flush=True)
    return 1 if any(r.corruptions for r in results) else 0

