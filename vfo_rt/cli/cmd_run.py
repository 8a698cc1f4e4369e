"""`vfo-rt run`: start the control service."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from vfo_rt.io.lock import StateDirLock
    from vfo_rt.service.service import Service


# Time, level, source, text: the journal adds its own time stamp, a file keeps this one.
LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def _default_state_dir() -> Path:
    from vfo_rt.service.service import default_state_dir

    return default_state_dir()


def add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", default="tcp:127.0.0.1:5760", metavar="URL",
                   help="firmware link (tcp:/tcpin:/udpin:/udpout: or a serial device); "
                        "default tcp:127.0.0.1:5760, where vfo-sim and ArduPilot SITL listen")
    p.add_argument("--gcs", action="append", metavar="URL",
                   help="ground-station link, repeatable; default udpout:127.0.0.1:14550")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (115200)")
    p.add_argument("--sysid", type=int, default=None,
                   help="MAVLink system id (default: the stored SYSID_THISMAV parameter, else 1)")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="control rate, 10..500 Hz (default: VFO_RATE_HZ parameter, 50)")
    p.add_argument("--clock", choices=("wall", "vehicle"), default="wall",
                   help="wall: fixed-rate deadlines on the monotonic clock; vehicle: one tick "
                        "per odometry sample at the firmware's time (for --speedup/--lockstep)")
    p.add_argument("--state-dir", type=Path, default=None,
                   help="where mission and parameters persist (default $XDG_STATE_HOME/vfo-rt, "
                        "else ~/.local/state/vfo-rt); one vfo-rt run per state directory: a "
                        "second one on the same directory refuses to start")
    p.add_argument("--no-state", action="store_true",
                   help="persist nothing; this also takes no state-directory lock, so nothing "
                        "stops a second controller on the same rover")
    p.add_argument("--control-log", type=Path, default=None,
                   help="write per-tick controller internals as JSON lines")
    p.add_argument("--tlog", type=Path, default=None, help="record a MAVProxy-style .tlog")
    p.add_argument("--gcs-allow", default=None, metavar="IDS",
                   help="comma-separated ground-station system ids allowed to change state")
    p.add_argument("--signing-key", type=Path, default=None,
                   help="32-byte MAVLink 2 signing key file for the ground-station links")
    p.add_argument("--realtime", type=int, nargs="?", const=50, default=None, metavar="PRIO",
                   help="run the loop under SCHED_FIFO at PRIO (default 50; needs root or "
                        "CAP_SYS_NICE, else a warning and normal scheduling)")
    p.add_argument("--cpus", default=None, metavar="LIST",
                   help="run only on these CPUs (e.g. 3, 0,2 or 2-3): a CPU of its own on a "
                        "robot; in lockstep the same CPU as the simulator (see docs/guide.md)")
    p.add_argument("--no-phase-lock", action="store_true",
                   help="wall clock: keep the tick grid where it started instead of placing "
                        "ticks just after odometry arrivals")
    p.add_argument("--no-short-slice", action="store_true",
                   help="wall clock: leave the loop's thread on the kernel's default "
                        "scheduler slice (by default it asks for the shortest, 0.1 ms, so "
                        "its wake-ups preempt other tasks; Linux 6.12+, no privilege needed)")
    p.add_argument("-v", "--verbose", action="store_true")


def _stored_sysid(state_dir: Path | None) -> int | None:
    """SYSID_THISMAV as persisted (it takes effect at the next start), validated."""
    if state_dir is None or not state_dir.is_dir():
        return None
    from vfo_rt.io.state_store import StateStore
    from vfo_rt.mavlink.params import ParamStore

    saved = StateStore(state_dir).load("params")
    if not isinstance(saved, dict) or "SYSID_THISMAV" not in saved:
        return None
    store = ParamStore()
    store.load({"SYSID_THISMAV": saved["SYSID_THISMAV"]})
    return int(store.get("SYSID_THISMAV"))


def build_service(args: argparse.Namespace) -> Service:
    from vfo_rt.io.links import open_link
    from vfo_rt.service.service import COMPANION_COMPID, Service, ServiceConfig

    if args.rate_hz is not None and not 10 <= args.rate_hz <= 500:
        raise ValueError(f"--rate-hz must be in 10..500, got {args.rate_hz}")
    state_dir = None if args.no_state else (args.state_dir or _default_state_dir())
    allow = None
    if args.gcs_allow:
        allow = frozenset(int(s) for s in args.gcs_allow.split(",") if s.strip())
    if args.sysid is not None and not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid must be in 1..255, got {args.sysid}")
    sysid = args.sysid or _stored_sysid(state_dir) or 1
    cfg = ServiceConfig(sysid=sysid, rate_hz=args.rate_hz, clock=args.clock, state_dir=state_dir,
                        gcs_allow=allow, control_log=args.control_log,
                        phase_lock=not args.no_phase_lock,
                        short_slice=not getattr(args, "no_short_slice", False))
    gcs_urls = args.gcs or ["udpout:127.0.0.1:14550"]
    signings: list[Any] = []  # one per ground-station link when signing, else none
    if getattr(args, "signing_key", None):
        from vfo_rt.mavlink.signing import link_signings

        # Every ground-station link signs and checks; the firmware link does not.
        signings = link_signings(args.signing_key.read_bytes(), len(gcs_urls))
    vehicle = open_link(args.vehicle, source_system=sysid, source_component=COMPANION_COMPID,
                        baud=args.baud)
    gcs = [open_link(u, source_system=sysid, source_component=1, baud=args.baud)
           for u in gcs_urls]
    for link, signing in zip(gcs, signings):
        link.set_signing(signing)
    if getattr(args, "tlog", None):
        from vfo_rt.io.tlog import record_links

        record_links([vehicle, *gcs], args.tlog)  # closed when the service closes its links
    return Service(cfg, vehicle, gcs)


def _lock_state(args: argparse.Namespace) -> StateDirLock | None:
    """The state directory's lock (None with --no-state); raises StateDirBusy or OSError."""
    from vfo_rt.io.lock import StateDirLock

    if args.no_state:
        return None
    return StateDirLock(args.state_dir or _default_state_dir()).acquire()


def cmd_run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format=LOG_FORMAT, stream=sys.stderr)
    from vfo_rt.io.lock import StateDirBusy

    try:
        lock = _lock_state(args)  # first: a second controller must not open any link
    except StateDirBusy as exc:
        print(f"vfo-rt run: {exc}; one controller per rover: stop that one, or give this one "
              "another --state-dir", file=sys.stderr)
        return 3
    except OSError as exc:
        print(f"vfo-rt run: cannot lock the state directory: {exc}", file=sys.stderr)
        return 2
    try:
        return _run_locked(args)
    finally:
        if lock is not None:
            lock.release()


def _run_locked(args: argparse.Namespace) -> int:
    try:
        if getattr(args, "cpus", None):
            from vfo_rt.io.affinity import parse_cpu_list, pin_process

            pin_process(parse_cpu_list(args.cpus))  # first: threads started later inherit it
        svc = build_service(args)
    except (ValueError, OSError) as exc:
        print(f"vfo-rt run: {exc}", file=sys.stderr)
        return 2
    from vfo_rt.core.vfo import IMPLEMENTATION

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"vfo-rt run: vehicle {args.vehicle}, gcs {', '.join(args.gcs or ['udpout:127.0.0.1:14550'])}, "
          f"{svc.rate_hz:g} Hz, clock {args.clock}, controller {IMPLEMENTATION}"
          + (f", CPUs {args.cpus}" if getattr(args, "cpus", None) else ""), flush=True)
    if args.realtime is not None:
        _go_realtime(args.realtime)  # after the service's helper threads have started
    try:
        svc.run(stop)
    finally:
        svc.close()
    logging.getLogger("vfo_rt.run").info("stopped after %d ticks", svc.counters.ticks)
    return 0


def _go_realtime(prio: int) -> None:
    """SCHED_FIFO for this thread only: on a busy computer the scheduler otherwise lets the
    loop wait behind other processes (p99.9 of the deadline error ~1.7 ms -> ~0.6 ms)."""
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(lo, min(hi, prio))))
        logging.getLogger("vfo_rt.run").info("SCHED_FIFO priority %d", max(lo, min(hi, prio)))
    except (AttributeError, OSError) as exc:
        logging.getLogger("vfo_rt.run").warning("--realtime refused (%s): normal scheduling", exc)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the control service",
                       description="The fixed-rate VFO controller between a rover's firmware "
                                   "and ground stations. Exit status: 0 stopped, 2 bad option "
                                   "or link, 3 state directory in use by another vfo-rt run.")
    add_run_options(p)
    p.set_defaults(func=cmd_run)
