"""Reliability scenarios for the vfo-rt service, end to end over loopback.

Each scenario starts the real simulator and service processes, injects one kind of fault and
sorts every trial into: success (every property held), clean failure (something did not get
done, but nothing was left wrong: e.g. an upload refused with the old mission intact) or
corruption (a state that must never happen: a mixed mission, a vehicle that kept driving,
parameters lost after a restart, a second ground station's upload taken mid-transfer).

    python -m tools.reliability [--trials N] [--only NAME,..] [--soak-ticks N]

prints one table. The scenario functions take small sizes for tests/e2e/test_reliability.py.

Layout: rig.py (constants, results, processes, ground station, driving helpers), missions.py,
uploads.py (upload_loss, two_gcs), driving.py (odom_faults, vehicle_cut, gcs_lost),
restarts.py (sigkill_restart, state_store, sim_restart), soak.py, report.py (table, command line).
This package re-exports the names the tests use.
Every wait is bounded, every process, socket and thread is closed on the way out.
"""

from dataclasses import replace

import numpy as np

from tools.reliability.driving import gcs_lost, odom_faults, vehicle_cut
from tools.reliability.missions import random_mission, shifted_sima, sima
from tools.reliability.report import DEFAULT_TRIALS, SCENARIOS, format_table, main, run
from tools.reliability.restarts import sigkill_restart, sim_restart, state_store
from tools.reliability.rig import (
    CLEAN,
    CORRUPT,
    SUCCESS,
    UNCONFIRMED,
    Checks,
    ScenarioResult,
    Trial,
)
from tools.reliability.soak import parse_loop_stats, soak
from tools.reliability.uploads import two_gcs, upload_loss
from vfo_rt.testing import same_mission

__all__ = [
    "CLEAN",
    "CORRUPT",
    "DEFAULT_TRIALS",
    "SCENARIOS",
    "SUCCESS",
    "UNCONFIRMED",
    "Checks",
    "ScenarioResult",
    "Trial",
    "format_table",
    "gcs_lost",
    "main",
    "np",
    "odom_faults",
    "parse_loop_stats",
    "random_mission",
    "replace",
    "run",
    "same_mission",
    "shifted_sima",
    "sigkill_restart",
    "sim_restart",
    "sima",
    "soak",
    "state_store",
    "two_gcs",
    "upload_loss",
    "vehicle_cut",
]
