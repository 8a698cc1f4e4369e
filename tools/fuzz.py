"""A longer hostile-input campaign against the service's receive path.

    python -m tools.fuzz [--seconds 60] [--atheris]

Feeds the same in-memory Service the tests use. With --atheris (pip install atheris) the
inputs are coverage-guided; without it they come from a seeded generator of random bytes,
mutated valid frames and valid messages with hostile fields. It stops at the first escaped
exception or changed mission/parameters and prints the input that did it.
"""

from __future__ import annotations

import argparse
import random
import sys
import time

from vfo_rt.clock import SimClock
from vfo_rt.memlink import MemoryLink, encoder, hostile_inputs
from vfo_rt.mission import to_mission_item_int
from vfo_rt.mission_files import builtin_mission, read_mission_file
from vfo_rt.service import Service, ServiceConfig


def make_service():
    from pymavlink.dialects.v20 import ardupilotmega as mav

    clock = SimClock(100.0)
    veh, gcs = MemoryLink(1, 191), MemoryLink(1, 1)
    svc = Service(ServiceConfig(), veh, [gcs], clock=clock, wall=clock)
    enc = encoder(255, 190)
    items = read_mission_file(builtin_mission("simA"))
    gcs.inbox.append(bytes(mav.MAVLink_mission_count_message(1, 1, len(items), 0).pack(enc)))
    svc.read_links(clock.now())
    for it in items:
        gcs.inbox.append(bytes(to_mission_item_int(it, 1, 1).pack(enc)))
        svc.read_links(clock.now())
    gcs.sent.clear()
    return svc, gcs, clock


def one_input(state, data: bytes) -> None:
    svc, gcs, clock = state
    mission, params = svc.missions.mission, svc.params.snapshot()
    gcs.inbox.append(data)
    clock.advance(0.02)
    svc.tick(clock.now(), clock.now())
    gcs.sent.clear()
    if svc.counters.exceptions:
        raise AssertionError(f"an exception escaped a handler on input {data!r}")
    if svc.missions.mission != mission or svc.params.snapshot() != params or svc.armed:
        raise AssertionError(f"state changed by hostile input {data!r}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.fuzz", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--atheris", action="store_true", help="coverage-guided (needs atheris)")
    args, rest = ap.parse_known_args(argv)
    state = make_service()
    if args.atheris:
        try:
            import atheris
        except ImportError:
            print("atheris is not installed: pip install atheris", file=sys.stderr)
            return 2
        atheris.Setup([sys.argv[0], f"-max_total_time={int(args.seconds)}", *rest],
                      lambda data: one_input(state, data))
        atheris.Fuzz()
        return 0
    rnd = random.Random(args.seed)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < args.seconds:
        for data in hostile_inputs(rnd, 1000):
            one_input(state, data)
        n += 1000
    dt = time.monotonic() - t0
    print(f"{n} inputs in {dt:.1f} s ({n / dt:.0f}/s): no escaped exception, state unchanged")
    return 0


if __name__ == "__main__":
    sys.exit(main())
