"""The service end to end: the real simulator process in lockstep, the real service process,
and a pymavlink ground station, all over loopback."""

from __future__ import annotations

import math
import re
import time
from dataclasses import replace

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.paper import set_paper_params, tables
from vfo_rt.cli.mission_client import MissionTransferError, download, upload
from vfo_rt.mavlink import modes
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import to_mission_item_int
from vfo_rt.testing import GroundStation, Harness, same_mission, start_service, start_sim

START = "0,-4,3.5"


@pytest.fixture
def rig(tmp_path):
    procs = Harness()
    gcs = None
    try:
        _sim, port = start_sim(procs, "--lockstep", "--start", START)
        _svc, gport = start_service(procs, port, "--clock", "vehicle", "--rate-hz", "100",
                                    "--state-dir", str(tmp_path / "state"))
        gcs = GroundStation(gport)
        gcs.wait_heartbeat()
        yield gcs
    finally:
        if gcs is not None:
            gcs.close()
        procs.close()


def fly(gcs: GroundStation, mission: str, profile: int = 0) -> dict[int, float]:
    if profile == 0:
        set_paper_params(gcs)
    assert gcs.set_param("VFO_PROFILE", profile).param_value == profile
    upload(gcs.conn, read_mission_file(builtin_mission(mission)))
    assert gcs.arm().result == mav.MAV_RESULT_ACCEPTED
    assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
    done = gcs.wait_text(r"Mission complete", timeout=90)
    assert done, gcs.statustexts
    times = {}
    for t in gcs.statustexts:
        if m := re.search(r"Reached waypoint #(\d+) at ([\d.]+) s", t):
            times[int(m.group(1))] = float(m.group(2))
    return times


@pytest.mark.parametrize("sim", ["SimA", "SimB"])
def test_paper_missions_through_the_service(rig, sim):
    gcs = rig
    times = fly(gcs, sim.lower().replace("sim", "sim"), profile=0)
    items = read_mission_file(builtin_mission(sim))
    wp_seqs = [it.seq for it in items[1:] if it.command == mav.MAV_CMD_NAV_WAYPOINT]
    assert sorted(times) == wp_seqs
    assert gcs.reached[: len(wp_seqs)] == wp_seqs
    ref = tables()[sim]
    by_index = [times[s] for s in wp_seqs]
    for i in (2, 3, 4):
        assert by_index[i - 1] == pytest.approx(ref["segments"][str(i)]["tau"], abs=0.2)
    assert by_index[-1] == pytest.approx(ref["tau_N"], abs=0.3)
    # final pose as the service reports it to the ground station
    gcs.conn.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0, 0, 0, 0, 0, 0)
    lpn = gcs.recv(["LOCAL_POSITION_NED"], 5)
    att = gcs.recv(["ATTITUDE"], 5)
    assert math.hypot(lpn.x - 1.5, lpn.y - 1.5) <= 0.005 + 1e-4
    assert abs(math.remainder(att.yaw - 1.57, 2 * math.pi)) < 0.01
    hb = gcs.recv(["HEARTBEAT"], 3, cond=lambda m: m.get_srcComponent() == 1)
    assert hb.custom_mode == 4  # back in HOLD


def test_refused_uploads_leave_the_mission(rig):
    gcs = rig
    good = read_mission_file(builtin_mission("simA"))
    upload(gcs.conn, good)
    bad_cases = []
    # MISSION_ITEM_INT can't carry a NaN position; a NaN acceptance radius it can.
    bad_cases.append((replace(good[2], param2=math.nan), "MAV_MISSION_INVALID_PARAM2"))
    bad_cases.append((replace(good[2], frame=mav.MAV_FRAME_BODY_NED), "UNSUPPORTED_FRAME"))
    bad_cases.append((replace(good[2], command=mav.MAV_CMD_NAV_LOITER_UNLIM), "UNSUPPORTED"))
    bad_cases.append((replace(good[2], x=good[1].x, y=good[1].y), "MAV_MISSION_INVALID"))
    for bad, name in bad_cases:
        items = list(good)
        items[2] = bad
        with pytest.raises(MissionTransferError) as ei:
            upload(gcs.conn, items)
        assert name in str(ei.value)
        assert same_mission(download(gcs.conn), good)



def test_upload_that_stops_half_way_times_out_and_changes_nothing(rig):
    gcs = rig
    good = read_mission_file(builtin_mission("simA"))
    upload(gcs.conn, good)
    other = [replace(it, x=it.x + 0.5) for it in good]
    c = gcs.conn
    c.mav.mission_count_send(1, 1, len(other), mav.MAV_MISSION_TYPE_MISSION)
    sent = 0
    t0 = time.monotonic()
    while sent < 3:  # answer the first three requests, then go silent
        req = gcs.recv(["MISSION_REQUEST_INT"], 2)
        assert req is not None and req.seq == sent
        c.mav.send(to_mission_item_int(other[sent], 1, 1))
        sent += 1
    requests = 0
    ack = None
    while ack is None and time.monotonic() - t0 < 5:
        m = gcs.recv(["MISSION_REQUEST_INT", "MISSION_ACK"], 5)
        if m is not None and m.get_type() == "MISSION_ACK":
            ack = m
        elif m is not None:
            assert m.seq == 3  # it keeps asking for the item it misses
            requests += 1
    assert ack is not None and ack.type == mav.MAV_MISSION_OPERATION_CANCELLED
    assert 1 <= requests <= 6  # retries per the mission protocol, then it gives up
    assert time.monotonic() - t0 < 3.0
    assert gcs.wait_text(r"timed out", 2)
    assert same_mission(download(gcs.conn), good)
