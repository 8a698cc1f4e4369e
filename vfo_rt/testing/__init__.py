"""Test and tooling support above the service layer: a process harness (`Harness`, the
`start_*` launchers) and a scripted ground station (`GroundStation`), shared by the tests,
`tools/` and `vfo-rt demo`. Nothing below `vfo_rt.cli` may import it."""

from vfo_rt.testing.ground import SERVICE, GcsError, GroundStation, accepted, param_id
from vfo_rt.testing.harness import (
    LISTENING_TCP,
    LO,
    STOP_GRACE_S,
    Harness,
    HarnessError,
    free_port,
    stop_processes,
)
from vfo_rt.testing.launch import service_args, start_service, start_sim, start_sim_serial
from vfo_rt.testing.missions import same_mission

__all__ = [
    "LISTENING_TCP", "LO", "SERVICE", "STOP_GRACE_S", "GcsError", "GroundStation", "Harness",
    "HarnessError", "accepted", "free_port", "param_id", "same_mission", "service_args",
    "start_service", "start_sim", "start_sim_serial", "stop_processes",
]
