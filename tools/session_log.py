"""One full operator session against vfo-sim, and the service's log as the operator reads it.

    python -m tools.session_log [--speedup K] [-v]

Start vfo-sim and `vfo-rt run`, upload SimA, try an upload the service must refuse (a way-point
10 km away), arm, AUTO, cut the firmware link (vfo-sim killed), bring it back (restarted on
the same port: a firmware that rebooted), arm and AUTO again, wait for "Mission complete",
stop the service; then print everything `vfo-rt run` wrote (stdout and stderr).
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from vfo_rt.cli.mission_client import MissionTransferError
from vfo_rt.mavlink import modes
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim


def session(speedup: float, verbose: bool) -> str:
    items = read_mission_file(builtin_mission("simA"))
    far = [*items[:2], replace(items[2], x=10_000.0), *items[3:]]  # 10 km: over VFO_MAX_DIST
    sim_args = ("--speedup", f"{speedup:g}")
    with tempfile.TemporaryDirectory(prefix="vfo-session-") as tmp, Harness() as h:
        sim, port = start_sim(h, *sim_args)
        svc, gport = start_service(h, port, "--clock", "vehicle", "--state-dir",
                                   str(Path(tmp) / "state"), *(["-v"] if verbose else []))
        gcs = GroundStation(gport, harness=h)
        h.stack.callback(gcs.close)
        gcs.wait_heartbeat()
        gcs.upload(items)
        gcs.wait_text(r"^Mission: \d+ WP", timeout=10)  # the report follows the ACK
        try:
            gcs.upload(far)
        except MissionTransferError:
            pass  # refused, as it must be: the log says why
        gcs.idle(0.5)
        gcs.arm()
        gcs.set_mode(modes.AUTO)
        gcs.wait_text(r"Reached waypoint #2", timeout=60)
        h.stop(sim, signal.SIGKILL)  # the firmware link is cut
        gcs.wait_text(r"Firmware link lost", timeout=10)
        gcs.idle(2.0)
        start_sim(h, *sim_args, port=port)  # back, as a firmware that rebooted
        gcs.wait_text(r"Firmware link back", timeout=15)
        gcs.wait_text(r"Disarmed", timeout=15)
        gcs.idle(1.0)
        gcs.arm()
        gcs.set_mode(modes.AUTO)
        if gcs.wait_text(r"Mission complete", timeout=120) is None:
            print("no 'Mission complete' within 120 s", file=sys.stderr)
        gcs.idle(0.5)
        h.stop(svc)
        return h.output(svc)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=4.0, help="vfo-sim speed-up (4)")
    ap.add_argument("-v", "--verbose", action="store_true", help="run the service with -v")
    args = ap.parse_args()
    t0 = time.monotonic()
    out = session(args.speedup, args.verbose)
    sys.stdout.write(out)
    print(f"[session took {time.monotonic() - t0:.1f} s]", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
