"""Another onboard controller on the same firmware (vfo_rt.mavlink.other_controllers), sans-IO,
then through FirmwareSide and the service: said once per episode, as a warning."""

from __future__ import annotations

import logging
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_service_unit import Rig, stamped
from vfo_rt.mavlink.firmware_side import FirmwareSide
from vfo_rt.mavlink.other_controllers import EPISODE_GAP_S, OtherControllers

US = (1, 191)


def msg_from(sysid: int, compid: int, m: Any) -> Any:
    return stamped(mav.MAVLink(None, srcSystem=sysid, srcComponent=compid), m)


def heartbeat(sysid: int, compid: int, kind: int = mav.MAV_TYPE_ONBOARD_CONTROLLER) -> Any:
    return msg_from(sysid, compid, mav.MAVLink_heartbeat_message(
        kind, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3))


def setpoint(sysid: int, compid: int, target: int = 1) -> Any:
    return msg_from(sysid, compid, mav.MAVLink_set_position_target_local_ned_message(
        0, target, 1, mav.MAV_FRAME_BODY_NED, 0b0000011111000111, 0, 0, 0, 0.5, 0, 0,
        0, 0, 0, 0, 0.1))


def test_a_companion_heartbeat_from_another_system_warns_once_per_episode():
    oc = OtherControllers(*US[:1], fw_sysid=1)
    for k in range(20):
        oc.see(heartbeat(7, 191), 0.5 * k)
    assert oc.reports == [(True, "Another onboard controller on the firmware link: sys 7 comp 191")]
    oc.reports.clear()
    oc.expire(9.5 + EPISODE_GAP_S - 0.1)
    assert oc.reports == [] and oc.active
    oc.expire(9.5 + EPISODE_GAP_S + 0.1)
    assert oc.reports == [(False, f"Other controller sys 7 comp 191 silent for {EPISODE_GAP_S:g} s")]
    assert not oc.active
    oc.reports.clear()
    oc.see(heartbeat(7, 191), 30.0)  # a new episode warns again
    assert [w for w, _ in oc.reports] == [True]


def test_ours_the_firmware_and_ground_stations_are_not_other_controllers():
    oc = OtherControllers(1, fw_sysid=1)
    oc.see(heartbeat(1, 191), 0.0)  # our own heartbeat echoed on a shared link
    oc.see(heartbeat(1, 1, mav.MAV_TYPE_GROUND_ROVER), 0.0)  # the firmware
    oc.see(heartbeat(255, 190, mav.MAV_TYPE_GCS), 0.0)  # a ground station
    oc.see(setpoint(*US), 0.0)  # our own setpoint echoed
    oc.see(setpoint(9, 191, target=5), 0.0)  # to another vehicle
    assert oc.reports == [] and not oc.active


def test_setpoints_we_did_not_send_warn_once_even_beside_its_heartbeat():
    oc = OtherControllers(1, fw_sysid=1)
    for k in range(10):
        oc.see(setpoint(1, 195), 0.02 * k)  # same system, another component
    oc.see(heartbeat(3, 191), 0.3)
    oc.see(setpoint(3, 191), 0.3)
    oc.see(setpoint(3, 191), 0.4)
    assert oc.reports == [
        (True, "Setpoints to the firmware not sent by us: from sys 1 comp 195"),
        (True, "Another onboard controller on the firmware link: sys 3 comp 191"),
        (True, "Setpoints to the firmware not sent by us: from sys 3 comp 191"),
    ]


def test_firmware_side_hears_other_systems_too():
    fw = FirmwareSide(1, fw_sysid=1, fw_compid=1)
    fw.handle(heartbeat(7, 191), 1.0)  # not the firmware's system: ignored for the rest
    assert [w for w, _ in fw.others.reports] == [True]
    assert fw.fw_mode is None


def test_the_service_warns_the_ground_station_and_its_log_once(caplog):
    caplog.set_level(logging.INFO)
    r = Rig()
    r.tick(5)
    mark = len(r.got)
    for _ in range(100):  # 2 s of another controller beating at 25 Hz
        r.veh.inbox.append(heartbeat(7, 191))
        r.tick()
    warned = [m for m in r.msgs("STATUSTEXT", mark) if "Another onboard controller" in m.text]
    assert len(warned) == 1 and warned[0].severity == mav.MAV_SEVERITY_WARNING
    logged = [rec for rec in caplog.records if "Another onboard controller" in rec.getMessage()]
    assert len(logged) == 1 and logged[0].levelno == logging.WARNING
    r.tick(int((EPISODE_GAP_S + 1) * 50))
    assert any("silent for" in t for t in r.texts(mark))
