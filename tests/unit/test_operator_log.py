"""The operator's log (vfo_rt.service.oplog) through the service without sockets: what the
ground station is told is logged once at a matching level, state transitions from the table,
-v protocol detail, and nothing at all per control tick."""

from __future__ import annotations

import logging

from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_service_unit import ACC, Rig, sim_a
from vfo_rt.mavlink.modes import AUTO
from vfo_rt.mavlink.types import statustext
from vfo_rt.service.oplog import level_of, log_statustexts


def messages(caplog, name: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == name]


def test_a_long_statustext_is_logged_once_whole_at_its_level(caplog):
    caplog.set_level(logging.DEBUG)
    long = "Mission rejected: " + "x" * 120
    log_statustexts([*statustext(mav.MAV_SEVERITY_ERROR, long),
                     *statustext(mav.MAV_SEVERITY_INFO, "Armed")])
    recs = [r for r in caplog.records if r.name == "vfo_rt.status"]
    assert [(r.levelno, r.getMessage()) for r in recs] == [
        (logging.ERROR, long), (logging.INFO, "Armed")]


def test_severity_levels():
    assert level_of(mav.MAV_SEVERITY_CRITICAL) == logging.CRITICAL
    assert level_of(mav.MAV_SEVERITY_ERROR) == logging.ERROR
    assert level_of(mav.MAV_SEVERITY_WARNING) == logging.WARNING
    assert level_of(mav.MAV_SEVERITY_NOTICE) == level_of(mav.MAV_SEVERITY_INFO) == logging.INFO
    assert level_of(mav.MAV_SEVERITY_DEBUG) == logging.DEBUG


def test_the_story_of_a_mission_and_silence_while_it_drives(caplog):
    caplog.set_level(logging.INFO)
    r = Rig()
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert r.arm() == ACC and r.set_mode(AUTO) == ACC
    r.tick(5)
    said = messages(caplog, "vfo_rt.status")
    assert said[0].startswith("Mission: 5 WP, predicted ")
    assert said[1].startswith("max ") and " m off at WP" in said[1]  # the predicted path
    assert said[2:4] == ["Armed", "AUTO: mission started"]
    told = r.texts()
    assert said == told  # every STATUSTEXT, once, in order
    assert [t for t in messages(caplog, "vfo_rt.state") if not t.startswith("firmware:")] == [
        "mission: no mission -> ready (new mission)",
        "arming: disarmed -> arming (arm)",
        "arming: arming -> armed (autopilot armed in GUIDED)",
        "mission: ready -> AUTO, not started (set AUTO)",
        "mission: AUTO, not started -> AUTO, under way (controller stepped)",
    ]
    r.tick(100)  # the firmware's own state (1 Hz heartbeat) reaches the upkeep job
    n = len(caplog.records)
    r.tick(40)  # driving between way-points: nothing to tell, no record per tick
    assert [rec.getMessage() for rec in caplog.records[n:]] == []


def test_verbose_adds_each_mission_transfer_step(caplog):
    caplog.set_level(logging.DEBUG, logger="vfo_rt.protocol")
    r = Rig()  # -v is read when the service starts
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    steps = [s for s in messages(caplog, "vfo_rt.protocol") if " firmware " not in s]
    assert any(s.startswith("to firmware (fake:): COMMAND_LONG") for s in
               messages(caplog, "vfo_rt.protocol"))  # the stream requests
    assert steps[0].startswith("from 255/190 (via fake:): MISSION_COUNT")
    assert sum("MISSION_REQUEST_INT" in s for s in steps) == len(sim_a())
    assert sum(": MISSION_ITEM_INT" in s for s in steps) == len(sim_a())
    assert sum(s.startswith("to 255/190: MISSION_ACK") for s in steps) == 1


def test_without_verbose_no_protocol_detail(caplog):
    caplog.set_level(logging.INFO)
    r = Rig()
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert messages(caplog, "vfo_rt.protocol") == []
