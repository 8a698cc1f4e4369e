"""The service in real time (no lockstep) against `vfo-sim --speedup 10`, and the service
carrying on when the simulator process is restarted under it."""

from __future__ import annotations

import re
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.paper import set_paper_params, tables
from vfo_rt.cli.mission_client import upload
from vfo_rt.mavlink import modes
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim

START = "0,-4,3.5"
SPEEDUP = "10"


@pytest.fixture
def procs():
    p = Harness()
    try:
        yield p
    finally:
        p.close()


def passing_times(texts: list[str]) -> dict[int, float]:
    out = {}
    for t in texts:
        if m := re.search(r"Reached waypoint #(\d+) at ([\d.]+) s", t):
            out[int(m.group(1))] = float(m.group(2))
    return out


def test_sim_a_in_real_time_speedup_10(procs, tmp_path):
    _sim, port = start_sim(procs, "--speedup", SPEEDUP, "--start", START)
    _svc, gport = start_service(procs, port, "--clock", "vehicle", "--rate-hz", "50",
                                "--no-state")
    gcs = GroundStation(gport)
    try:
        gcs.wait_heartbeat()
        set_paper_params(gcs)
        assert gcs.set_param("VFO_PROFILE", 0).param_value == 0
        items = read_mission_file(builtin_mission("simA"))
        upload(gcs.conn, items)
        assert gcs.arm().result == mav.MAV_RESULT_ACCEPTED
        assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
        t0 = time.monotonic()
        assert gcs.wait_text(r"Mission complete", timeout=30), gcs.statustexts
        wall = time.monotonic() - t0
        times = passing_times(gcs.statustexts)
        print("passing times", times, f"wall {wall:.2f} s")
        wp_seqs = [it.seq for it in items[1:] if it.command == mav.MAV_CMD_NAV_WAYPOINT]
        assert sorted(times) == wp_seqs
        ref = tables()["SimA"]
        by_index = [times[s] for s in wp_seqs]
        for i in (2, 3, 4):
            assert by_index[i - 1] == pytest.approx(ref["segments"][str(i)]["tau"], abs=0.5)
        assert by_index[-1] == pytest.approx(ref["tau_N"], abs=0.5)
        assert wall < 39.6 / 10 * 2  # it did run sped up, not in lockstep crawl
        hb = gcs.recv(["HEARTBEAT"], 3, cond=lambda m: m.get_srcComponent() == 1)
        assert hb.custom_mode == 4
    finally:
        gcs.close()


def test_service_carries_on_when_the_simulator_restarts(procs):
    sim, port = start_sim(procs, "--speedup", SPEEDUP, "--start", START)
    _svc, gport = start_service(procs, port, "--clock", "vehicle", "--rate-hz", "50",
                                "--no-state")
    gcs = GroundStation(gport)
    try:
        gcs.wait_heartbeat()
        upload(gcs.conn, read_mission_file(builtin_mission("simA")))
        assert gcs.arm().result == mav.MAV_RESULT_ACCEPTED
        assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
        assert gcs.wait_text(r"Reached waypoint #1 ", timeout=10)
        sim.terminate()
        sim.wait(5)
        assert gcs.wait_text(r"Firmware link lost", timeout=5), gcs.statustexts
        # same port again: the service reconnects by itself and asks for the streams again;
        # the new process's clock starts at 0, so the service knows it rebooted and disarms
        start_sim(procs, "--speedup", SPEEDUP, "--start", START, port=port)
        assert gcs.wait_text(r"Disarmed: firmware", timeout=10), gcs.statustexts
        hb = gcs.recv(["HEARTBEAT"], 3, cond=lambda m: m.get_srcComponent() == 1)
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 4
        deadline = time.monotonic() + 10
        while True:
            ack = gcs.arm()
            if ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED:
                break
            assert time.monotonic() < deadline, "arming refused after the simulator came back"
            time.sleep(0.2)
        assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
        # it drives on toward the current item (way-point 2) of the mission it had
        assert gcs.wait_text(r"Reached waypoint #2 ", timeout=15), gcs.statustexts
    finally:
        gcs.close()
