"""Starting the simulator and the service under a Harness, the same way for every caller."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from typing import Any

from vfo_rt.testing.harness import LISTENING_TCP, LO, START_TIMEOUT_S, Harness, free_port


def start_sim(h: Harness, *extra: str, port: int = 0,
              start: tuple[float, float, float] | None = None, prefix: Sequence[str] = (),
              timeout_s: float = START_TIMEOUT_S) -> tuple[subprocess.Popen[Any], int]:
    """vfo-sim on loopback TCP `port` (0: a free one), at `start` (theta, x, y) if given;
    returns (process, port) once it listens. `prefix` goes before "-m firmware_sim" (e.g. a
    profiler)."""
    pose = [] if start is None else ["--start={},{},{}".format(*start)]
    p = h.start([*prefix, "-m", "firmware_sim", "--tcp", f"{LO}:{port}", "--quiet", *pose,
                 *extra], name="vfo-sim")
    return p, int(h.wait_for(p, LISTENING_TCP, timeout_s).group(1))


def start_sim_serial(h: Harness, device: str, *extra: str,
                     timeout_s: float = START_TIMEOUT_S) -> subprocess.Popen[Any]:
    """vfo-sim on a serial device (e.g. a pty); returns once it listens."""
    p = h.start(["-m", "firmware_sim", "--serial", device, "--quiet", *extra], name="vfo-sim")
    h.wait_for(p, r"listening on serial:", timeout_s)
    return p


def service_args(vehicle: int | str, gcs_port: int, more_gcs: Sequence[str] = ()) -> list[str]:
    """`-m vfo_rt.cli run` toward `vehicle` (a sim's TCP port or a link URL) with a udpin
    ground-station port on loopback, plus `more_gcs` links."""
    url = f"tcp:{LO}:{vehicle}" if isinstance(vehicle, int) else vehicle
    args = ["-m", "vfo_rt.cli", "run", "--vehicle", url, "--gcs", f"udpin:{LO}:{gcs_port}"]
    for more in more_gcs:
        args += ["--gcs", more]
    return args


def start_service(h: Harness, vehicle: int | str, *extra: str, gcs_port: int | None = None,
                  more_gcs: Sequence[str] = (), prefix: Sequence[str] = (),
                  ) -> tuple[subprocess.Popen[Any], int]:
    """`vfo-rt run` (see service_args); returns (process, ground-station port) at once: a
    ground station's wait_heartbeat() is its readiness check."""
    gcs_port = gcs_port or free_port()
    p = h.start([*prefix, *service_args(vehicle, gcs_port, more_gcs), *extra], name="vfo-rt")
    return p, gcs_port
