"""The connection sequence QGroundControl runs against an ArduPilot vehicle, replayed with
pymavlink against the real service: heartbeat, AUTOPILOT_VERSION via REQUEST_MESSAGE, the
full parameter list, then mission (and fence/rally) download. Each step within QGC's own
timeouts."""

from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli.mission_client import download, upload
from vfo_rt.mavlink.params import PARAM_DEFS
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim


@pytest.fixture
def gcs():
    procs = Harness()
    g = None
    try:
        _sim, port = start_sim(procs, "--lockstep")
        _svc, gport = start_service(procs, port, "--clock", "vehicle", "--no-state")
        g = GroundStation(gport)  # QGC is sys 255 comp 190, as here
        yield g
    finally:
        if g is not None:
            g.close()
        procs.close()


def test_qgc_connection_sequence(gcs):
    hb = gcs.wait_heartbeat()
    assert hb.type == mav.MAV_TYPE_GROUND_ROVER and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == 4

    t0 = time.monotonic()
    ack = gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    av = gcs.recv(["AUTOPILOT_VERSION"], 2)
    assert av is not None and av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2

    gcs.conn.mav.param_request_list_send(1, 1)
    seen: dict[int, str] = {}
    deadline = time.monotonic() + 3  # QGC re-requests missing ones after a few seconds
    count = None
    while time.monotonic() < deadline and (count is None or len(seen) < count):
        pv = gcs.recv(["PARAM_VALUE"], 1)
        if pv is not None:
            count = pv.param_count
            seen[pv.param_index] = pv.param_id
    assert count == len(PARAM_DEFS) and sorted(seen) == list(range(count))

    # ArduPilot integer parameters come cast to float with an integer type
    gcs.conn.mav.param_request_read_send(1, 1, b"VFO_RATE_HZ", -1)
    pv = gcs.recv(["PARAM_VALUE"], 2, cond=lambda m: m.param_id == "VFO_RATE_HZ")
    assert pv.param_type == mav.MAV_PARAM_TYPE_INT32 and pv.param_value == 50.0

    upload(gcs.conn, read_mission_file(builtin_mission("simA")))
    items = download(gcs.conn)
    assert len(items) == 6 and items[0].seq == 0
    for mtype in (mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY):
        gcs.conn.mav.mission_request_list_send(1, 1, mtype)
        c = gcs.recv(["MISSION_COUNT"], 2, cond=lambda m, t=mtype: m.mission_type == t)
        assert c is not None and c.count == 0
    assert time.monotonic() - t0 < 10
