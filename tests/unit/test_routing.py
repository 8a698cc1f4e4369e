"""The routing table: what the service forwards between the autopilot and ground stations."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink import routing as rt

M = mav.MAVLink(None)


def cmd(command: int, p1: float = 0) -> mav.MAVLink_command_long_message:
    return mav.MAVLink_command_long_message(1, 1, command, 0, p1, 0, 0, 0, 0, 0, 0)


def fw(msg) -> str:
    return rt.classify(msg, rt.FROM_FIRMWARE)


def st(msg) -> str:
    return rt.classify(msg, rt.FROM_STATION)


def test_the_autopilots_telemetry_is_forwarded_and_what_the_service_builds_is_not():
    assert fw(mav.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0, 0, 0, 0, 10)) == rt.FORWARD
    assert fw(mav.MAVLink_ekf_status_report_message(0, 0, 0, 0, 0, 0)) == rt.FORWARD
    assert fw(mav.MAVLink_vfr_hud_message(0, 0, 0, 0, 0, 0)) == rt.FORWARD
    assert fw(mav.MAVLink_battery_status_message(0, 0, 0, 0, [0] * 10, 0, 0, 0, 0)) == rt.FORWARD
    assert fw(mav.MAVLink_meminfo_message(0, 0)) == rt.FORWARD  # not listed: default forward
    for owned in (mav.MAVLink_heartbeat_message(10, 3, 0, 0, 0, 3),
                  mav.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0),
                  mav.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0),
                  mav.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0),
                  mav.MAVLink_nav_controller_output_message(0, 0, 0, 0, 0, 0, 0, 0),
                  mav.MAVLink_mission_item_reached_message(1),
                  mav.MAVLink_mission_count_message(0, 0, 3),
                  mav.MAVLink_home_position_message(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
                  mav.MAVLink_command_ack_message(400, 0)):
        assert fw(owned) == rt.OWNED, owned.get_type()
    assert fw(mav.MAVLink_sys_status_message(0, 0, 0, 0, 12000, 100, 80, 0, 0, 0, 0, 0, 0)) \
        == rt.MERGED
    assert fw(mav.MAVLink_statustext_message(6, b"Arm: Gyros inconsistent")) == rt.TEXT
    assert fw(mav.MAVLink_param_value_message(b"GUID_TIMEOUT", 3, 9, 1240, 5)) == rt.PARAMS


def test_station_commands_the_service_owns_and_those_it_forwards():
    assert st(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == rt.OWNED
    assert st(cmd(mav.MAV_CMD_DO_SET_MODE, 1)) == rt.OWNED
    assert st(cmd(mav.MAV_CMD_MISSION_START)) == rt.OWNED
    assert st(cmd(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)) == rt.FORWARD_IDLE
    assert st(cmd(mav.MAV_CMD_DO_MOTOR_TEST)) == rt.FORWARD_IDLE
    assert st(cmd(mav.MAV_CMD_DO_SET_RELAY)) == rt.FORWARD  # not listed: the autopilot's
    # stream commands: by the message they name
    smi = mav.MAV_CMD_SET_MESSAGE_INTERVAL
    assert st(cmd(smi, mav.MAVLINK_MSG_ID_ATTITUDE)) == rt.OWNED
    assert st(cmd(smi, mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT)) == rt.OWNED
    assert st(cmd(smi, mav.MAVLINK_MSG_ID_GPS_RAW_INT)) == rt.FORWARD
    assert st(cmd(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)) == rt.OWNED
    assert st(cmd(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_BATTERY_STATUS)) == rt.FORWARD
    assert st(cmd(smi, 60000)) == rt.OWNED  # unknown id: the service says UNSUPPORTED
    ci = mav.MAVLink_command_int_message(1, 1, 0, mav.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0,
                                         0, 0, 0)
    assert st(ci) == rt.OWNED


def test_station_messages():
    assert st(mav.MAVLink_set_mode_message(1, 1, 15)) == rt.OWNED
    assert st(mav.MAVLink_mission_count_message(1, 1, 3)) == rt.OWNED
    assert st(mav.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 2, 9)) == rt.PARAMS
    assert st(mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 8, 0x5E7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)) == rt.DROP
    assert st(mav.MAVLink_request_data_stream_message(1, 1, 0, 10, 1)) == rt.DROP
    assert st(mav.MAVLink_manual_control_message(1, 0, 0, 0, 0, 0)) == rt.FORWARD_IDLE
    assert st(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)) == rt.OWNED


def test_table_rows_document_every_rule():
    rows = rt.table()
    n = (len(rt.FIRMWARE_RULES) + len(rt.STATION_RULES) + len(rt.COMMAND_RULES)
         + len(rt.FIRMWARE_OWNED_PREFIXES) + len(rt.STATION_OWNED_PREFIXES)
         + len(rt.COMMAND_OWNED_PREFIXES) + 4)  # + the defaults, one row each
    assert len(rows) == n
    assert all(a in (rt.FORWARD, rt.FORWARD_IDLE, rt.OWNED, rt.PARAMS, rt.MERGED, rt.TEXT, rt.DROP)
               and why for _, _, a, why in rows)
    assert ("station", "MAV_CMD_COMPONENT_ARM_DISARM", rt.OWNED) in [r[:3] for r in rows]


def test_the_design_notes_carry_the_table_as_the_code_has_it():
    from pathlib import Path
    design = (Path(__file__).resolve().parents[2] / "docs" / "design.md").read_text()
    assert rt.markdown() in design
