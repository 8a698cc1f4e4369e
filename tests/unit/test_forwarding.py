"""Forwarding between the autopilot and the ground stations (router.Forwarder, routing.py's
rules) and the merged parameter list, through a Service on in-memory links (no sockets)."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import SimClock
from vfo_rt.io.memlink import MemoryLink, encoder
from vfo_rt.mavlink import param_merge
from vfo_rt.mavlink.signing import make_signing
from vfo_rt.service.service import Service, ServiceConfig

FW = encoder(1, 1)  # the autopilot
ST_A, ST_B = encoder(255, 190), encoder(42, 190)  # two ground stations


class Rig:
    def __init__(self, **cfg: Any) -> None:
        self.clock = SimClock(10.0)
        self.veh = MemoryLink(1, 191)
        self.gcs_a, self.gcs_b = MemoryLink(1, 1), MemoryLink(1, 1)
        self.svc = Service(ServiceConfig(**cfg), self.veh, [self.gcs_a, self.gcs_b],
                           clock=self.clock, wall=self.clock)
        self.got_a: list[Any] = []
        self.got_b: list[Any] = []
        self.to_fw: list[Any] = []

    def firmware(self, *msgs: Any) -> None:
        for m in msgs:
            self.veh.inbox.append(bytes(m.pack(FW)))

    def station(self, enc: mav.MAVLink, *msgs: Any, link: MemoryLink | None = None) -> None:
        for m in msgs:
            (link or self.gcs_a).inbox.append(bytes(m.pack(enc)))

    def tick(self, n: int = 1, dt_s: float = 0.02) -> None:
        for _ in range(n):
            self.clock.advance(dt_s)
            self.svc.tick(self.clock.now(), self.clock.now())
            self.collect()

    def collect(self) -> None:
        self.got_a += self.gcs_a.decode_sent()
        self.got_b += self.gcs_b.decode_sent()
        self.to_fw += self.veh.decode_sent()

    @staticmethod
    def of(got: list[Any], t: str) -> list[Any]:
        return [m for m in got if m.get_type() == t]

    def servo_cmds(self) -> list[Any]:
        """DO_SET_SERVO commands that reached the autopilot (the service sends its own)."""
        return [m for m in self.of(self.to_fw, "COMMAND_LONG")
                if m.command == mav.MAV_CMD_DO_SET_SERVO]


def gps() -> Any:
    return mav.MAVLink_gps_raw_int_message(1, 3, -353632610, 1491652300, 584000, 121, 150,
                                           0, 0, 10)


def servo_cmd() -> Any:
    return mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_SERVO, 0, 5, 1500,
                                            0, 0, 0, 0, 0)


def test_autopilot_telemetry_reaches_every_station_and_owned_copies_do_not():
    r = Rig()
    r.firmware(gps(), mav.MAVLink_vfr_hud_message(0.5, 0.5, 90, 10, 0, 0),
               mav.MAVLink_ekf_status_report_message(3, 0.1, 0.1, 0.1, 0.1, 0.1),
               mav.MAVLink_battery_status_message(0, 0, 1, 3000, [12600] + [65535] * 9, 150,
                                                  -1, -1, 77),
               # owned by the service: the autopilot's copies must not show
               mav.MAVLink_heartbeat_message(10, 3, 193, 99, 4, 3),
               mav.MAVLink_global_position_int_message(5, 111, 222, 0, 0, 0, 0, 0, 0),
               mav.MAVLink_ahrs2_message(0, 0, 1.0, 0, 111, 222),
               mav.MAVLink_mission_current_message(7))
    r.tick()
    for got in (r.got_a, r.got_b):
        assert r.of(got, "GPS_RAW_INT")[0].satellites_visible == 10
        assert r.of(got, "VFR_HUD") and r.of(got, "EKF_STATUS_REPORT")
        assert r.of(got, "BATTERY_STATUS")[0].battery_remaining == 77
        assert all(m.custom_mode != 99 for m in r.of(got, "HEARTBEAT"))
        assert all(m.lat != 111 for m in r.of(got, "GLOBAL_POSITION_INT"))
        assert not r.of(got, "AHRS2")
        assert all(m.seq != 7 for m in r.of(got, "MISSION_CURRENT"))
        assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in got)
    assert r.svc.forwarder.stats.to_stations == 4


def test_autopilot_battery_is_merged_into_the_services_sys_status():
    r = Rig()
    r.firmware(mav.MAVLink_sys_status_message(1, 1, 1, 0, 12600, 150, 77, 0, 0, 0, 0, 0, 0))
    r.tick(60)  # SYS_STATUS at 1 Hz
    sys_status = r.of(r.got_a, "SYS_STATUS")
    assert sys_status and all(m.onboard_control_sensors_present != 1 for m in sys_status)
    last = sys_status[-1]
    assert (last.voltage_battery, last.current_battery, last.battery_remaining) == (12600, 150, 77)


def test_forwarding_waits_for_the_control_job():
    """Reading the links queues; what is forwarded goes out with the step, after the jobs."""
    r = Rig()
    r.firmware(gps())
    r.station(ST_A, servo_cmd())
    r.svc.read_links(r.clock.now())
    r.collect()
    assert not r.of(r.got_a, "GPS_RAW_INT") and not r.servo_cmds()
    r.tick()
    assert r.of(r.got_a, "GPS_RAW_INT") and r.servo_cmds()


def test_a_forwarded_command_is_answered_to_the_station_that_asked():
    r = Rig()
    r.station(ST_B, servo_cmd(), link=r.gcs_b)
    r.tick()
    cmds = r.servo_cmds()
    assert len(cmds) == 1
    assert (cmds[0].get_srcSystem(), cmds[0].get_srcComponent()) == (42, 190)  # the station's
    # the autopilot answers the sender
    r.firmware(mav.MAVLink_command_ack_message(mav.MAV_CMD_DO_SET_SERVO, 0, 0, 0, 42, 190))
    r.tick()
    assert [a.result for a in r.of(r.got_b, "COMMAND_ACK")] == [0]
    assert not r.of(r.got_a, "COMMAND_ACK")
    assert r.svc.forwarder.stats.answers == 1
    # an answer to the service's own command is not a station's business
    r.firmware(mav.MAVLink_command_ack_message(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 0, 1, 191))
    r.tick()
    assert len(r.of(r.got_a + r.got_b, "COMMAND_ACK")) == 1


def test_what_the_service_owns_is_not_forwarded():
    r = Rig()
    r.station(ST_A, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
              mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                               0, 0, 0, 0, 0, 0),
              mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0,
                                               0, 0, 0),
              mav.MAVLink_mission_request_list_message(1, 1, 0),
              mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, 8, 0x5E7, 0, 0, 0,
                                                                 1, 0, 0, 0, 0, 0, 0, 0),
              mav.MAVLink_request_data_stream_message(1, 1, 0, 10, 1))
    r.tick()
    assert all(m.get_srcSystem() != 255 for m in r.to_fw)  # nothing of the station's
    assert r.svc.forwarder.stats.to_firmware == 0
    takeoff = [a for a in r.of(r.got_a, "COMMAND_ACK") if a.command == mav.MAV_CMD_NAV_TAKEOFF]
    assert takeoff[0].result == mav.MAV_RESULT_UNSUPPORTED  # answered by the service


def test_outside_the_allow_list_nothing_is_forwarded():
    r = Rig(gcs_allow=frozenset({255}))
    r.station(ST_B, servo_cmd(), mav.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0),
              link=r.gcs_b)
    r.tick()
    assert all(m.get_srcSystem() != 42 for m in r.to_fw)
    assert r.svc.counters.gcs_refused == 2
    r.station(ST_A, servo_cmd())
    r.tick()
    assert [m.get_srcSystem() for m in r.servo_cmds()] == [255]


def test_unsigned_frames_are_not_forwarded_when_signing_is_on():
    key = bytes(range(32))
    r = Rig()
    r.gcs_a.set_signing(make_signing(key, 1))
    time_msg = mav.MAVLink_system_time_message(1_700_000_000_000_000, 5)
    r.station(ST_A, servo_cmd(), time_msg)  # unsigned (SYSTEM_TIME the link itself lets in)
    r.tick()
    assert not r.servo_cmds() and not r.of(r.to_fw, "SYSTEM_TIME")
    signed = encoder(255, 190)
    signed.signing = make_signing(key, 7)
    r.station(signed, servo_cmd(), mav.MAVLink_system_time_message(1_700_000_000_000_000, 6))
    r.tick()
    assert len(r.servo_cmds()) == 1
    assert [m.time_boot_ms for m in r.of(r.to_fw, "SYSTEM_TIME")] == [6]


def test_moving_commands_are_refused_while_driving():
    r = Rig()
    r.svc.forwarder.driving = lambda: True
    r.station(ST_A, servo_cmd(), mav.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
    r.tick()
    assert not r.servo_cmds() and not r.of(r.to_fw, "MANUAL_CONTROL")
    acks = r.of(r.got_a, "COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(mav.MAV_CMD_DO_SET_SERVO,
                                                      mav.MAV_RESULT_DENIED)]
    assert any("refused while driving" in m.text for m in r.of(r.got_a, "STATUSTEXT"))
    assert r.svc.forwarder.stats.refused_driving == 2


def test_garbage_and_unpackable_messages_are_dropped_and_counted():
    r = Rig()
    r.veh.inbox.append(b"\xfd\x09garbage" * 20)
    r.gcs_a.inbox.append(b"\xfe\x05\x00\x00" + bytes(range(200)))
    bad = gps()
    bad.pack(FW)
    bad.lat = 1e30  # no int32: will not pack again
    r.svc.forwarder.from_firmware(bad, r.clock.now())
    r.firmware(gps())
    r.tick()
    assert r.svc.forwarder.stats.dropped == 1
    assert len(r.of(r.got_a, "GPS_RAW_INT")) == 1  # the good one still goes
    assert r.svc.counters.exceptions == 0


# ---- the merged parameter list ------------------------------------------------------------
FW_PARAMS = [("SCHED_LOOP_RATE", 50.0, 4), ("WP_SPEED", 2.0, 9), ("ATC_STR_RAT_MAX", 120.0, 9)]


def answer_list(r: Rig) -> None:
    for i, (name, value, t) in enumerate(FW_PARAMS):
        r.firmware(mav.MAVLink_param_value_message(name.encode(), value, t, len(FW_PARAMS), i))


def test_a_station_lists_vfo_and_autopilot_parameters_as_one():
    r = Rig()
    r.veh.on_connect()  # link up: the service fetches the autopilot's list
    r.collect()
    assert r.of(r.to_fw, "PARAM_REQUEST_LIST")
    answer_list(r)
    r.station(ST_A, mav.MAVLink_param_request_list_message(1, 1))
    r.tick(10)
    values = r.of(r.got_a, "PARAM_VALUE")
    n_vfo = len(r.svc.params)
    assert {m.param_count for m in values} == {n_vfo + 2}  # WP_SPEED is the VFO's
    assert sorted(m.param_index for m in values) == list(range(n_vfo + 2))
    by_name = {m.param_id: m for m in values}
    assert by_name["SCHED_LOOP_RATE"].param_value == 50.0
    assert by_name["WP_SPEED"].param_value == pytest.approx(r.svc.params.get("WP_SPEED"))
    # a set of the autopilot's goes to it, a VFO one stays here
    r.station(ST_A, mav.MAVLink_param_set_message(1, 1, b"ATC_STR_RAT_MAX", 90.0, 9),
              mav.MAVLink_param_set_message(1, 1, b"VFO_KP", 4.0, 9))
    r.tick()
    sets = r.of(r.to_fw, "PARAM_SET")
    assert [(m.param_id, m.param_value) for m in sets] == [("ATC_STR_RAT_MAX", 90.0)]
    assert r.svc.params.get("VFO_KP") == pytest.approx(4.0)
    r.firmware(mav.MAVLink_param_value_message(b"ATC_STR_RAT_MAX", 90.0, 9, 3, 2))
    r.tick()
    echo = [m for m in r.of(r.got_a, "PARAM_VALUE") if m.param_id == "ATC_STR_RAT_MAX"][-1]
    assert (echo.param_value, echo.param_count, echo.param_index) == (
        90.0, n_vfo + 2, by_name["ATC_STR_RAT_MAX"].param_index)


def test_without_firmware_parameters_the_list_is_the_vfo_one():
    r = Rig()
    r.station(ST_A, mav.MAVLink_param_request_list_message(1, 1))
    r.tick(int(param_merge.ABSENT_AFTER_S / 0.02) + 20)
    values = r.of(r.got_a, "PARAM_VALUE")
    assert len(values) == len(r.svc.params)
    assert {m.param_count for m in values} == {len(r.svc.params)}
