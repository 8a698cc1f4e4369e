"""Mission and parameters survive a restart of the service process (SIGTERM and SIGKILL); it
comes back in HOLD, disarmed. No simulator: the service keeps retrying its firmware link."""

from __future__ import annotations

import signal
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli.mission_client import download, upload
from vfo_rt.io.state_store import StateStore
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import GroundStation, Harness, free_port, same_mission, start_service


def wait_saved(state_dir, timeout_s: float = 5.0) -> None:
    """The state writer runs beside the loop: wait until both files hold the new state."""
    store = StateStore(state_dir)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        params, mission = store.load("params"), store.load("mission")
        if params and params.get("WP_SPEED") == pytest.approx(0.3) and mission:
            return
        time.sleep(0.02)
    raise AssertionError("state not saved")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_mission_and_parameters_survive_a_restart(tmp_path, sig):
    state = tmp_path / "state"
    nowhere = free_port(kind=1)  # a TCP port nobody listens on
    items = read_mission_file(builtin_mission("simA"))
    procs = Harness()
    try:
        svc, gport = start_service(procs, nowhere, "--state-dir", str(state))
        gcs = GroundStation(gport)
        gcs.wait_heartbeat()
        upload(gcs.conn, items)
        assert gcs.set_param("WP_SPEED", 0.3).param_value == pytest.approx(0.3)
        gcs.close()
        if sig == signal.SIGKILL:
            wait_saved(state)  # a kill gives no chance to flush: only what is on disk counts
        svc.send_signal(sig)
        rc = svc.wait(5)
        assert rc == (0 if sig == signal.SIGTERM else -signal.SIGKILL)

        _svc2, gport2 = start_service(procs, nowhere, "--state-dir", str(state))
        gcs = GroundStation(gport2)
        hb = gcs.wait_heartbeat()
        assert hb.custom_mode == 4 and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert same_mission(download(gcs.conn), items)
        assert gcs.get_param("WP_SPEED").param_value == pytest.approx(0.3)
        gcs.close()
    finally:
        procs.close()
