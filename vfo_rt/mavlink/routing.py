"""Who owns which MAVLink message with a real autopilot behind the service: the one table.

The service sits between ground stations and the autopilot. A station talks to the service
only, so the autopilot's own telemetry, parameters and commands must reach it through the
service, while what the service owns (mission protocol, mode, arming, the VFO telemetry it
builds) is never duplicated or contradicted by a forwarded copy. `classify()` answers one
question for each message: what happens to it.

Actions:
- FORWARD: re-sent unchanged to the other side (from the autopilot: to every station; from a
  station: to the autopilot, after the same trust checks, allow-list and signing, as what the
  service handles itself; the autopilot's answer, a COMMAND_ACK for example, goes back to the
  station that asked).
- FORWARD_IDLE: like FORWARD, but only while the service is not driving (things that move the
  rover or disturb the autopilot: manual control, motor tests, calibration, reboot); refused
  with a COMMAND_ACK DENIED / a STATUSTEXT while it drives.
- OWNED: the service consumes it and answers itself; never forwarded either way.
- PARAMS: the parameter protocol, merged by vfo_rt/mavlink/param_merge.py.
- MERGED: the autopilot's message is not forwarded, its fields are folded into the service's
  own (SYS_STATUS battery fields), so the station sees one SYS_STATUS.
- TEXT: the autopilot's STATUSTEXT, re-emitted by the service with an "fw: " prefix.
- DROP: neither forwarded nor used.

Anything from the autopilot not named here is FORWARD (its telemetry is the station's
business); anything from a station not named here is FORWARD too (messages the service does
not know are the autopilot's), except the prefixes in OWNED_PREFIXES.
"""

from __future__ import annotations

from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mav

FORWARD: Final = "forward"
FORWARD_IDLE: Final = "forward_idle"
OWNED: Final = "owned"
PARAMS: Final = "params"
MERGED: Final = "merged"
TEXT: Final = "text"
DROP: Final = "drop"

FROM_FIRMWARE: Final = "firmware"
FROM_STATION: Final = "station"

# ---- from the autopilot ---------------------------------------------------------------
FIRMWARE_RULES: dict[str, tuple[str, str]] = {
    # the service's identity and state: its own HEARTBEAT says mode/armed as the service sees it
    "HEARTBEAT": (OWNED, "the service's HEARTBEAT carries mode and armed state"),
    "COMMAND_ACK": (OWNED, "answers to the service's commands; a forwarded command's answer "
                           "goes to the station that asked (its target is the station's ids)"),
    # the VFO telemetry it builds itself from the same pose
    "LOCAL_POSITION_NED": (OWNED, "VFO telemetry (the pose the controller uses)"),
    "ATTITUDE": (OWNED, "VFO telemetry"),
    "ATTITUDE_QUATERNION": (OWNED, "a second attitude would contradict ATTITUDE"),
    "ODOMETRY": (OWNED, "pose input"),
    "GLOBAL_POSITION_INT": (OWNED, "VFO telemetry (from the pose and the origin)"),
    "NAV_CONTROLLER_OUTPUT": (OWNED, "the VFO controller's, not the autopilot's"),
    "POSITION_TARGET_LOCAL_NED": (OWNED, "echo of the service's own setpoints"),
    "POSITION_TARGET_GLOBAL_INT": (OWNED, "the autopilot's own navigation target"),
    "HOME_POSITION": (OWNED, "the service answers for the mission frame"),
    "GPS_GLOBAL_ORIGIN": (OWNED, "the service answers for the mission frame"),
    "EXTENDED_SYS_STATE": (OWNED, "landed state: the service's"),
    "MISSION_CURRENT": (OWNED, "the VFO mission, not the autopilot's"),
    "AUTOPILOT_VERSION": (OWNED, "the service answers with its own capabilities"),
    "SYS_STATUS": (MERGED, "battery fields (voltage, current, remaining) go into the "
                           "service's SYS_STATUS; sensor health stays the service's"),
    "STATUSTEXT": (TEXT, "relayed as 'fw: ...' so the operator sees the autopilot's words "
                         "(arming refusals, EKF, failsafes)"),
    "PARAM_VALUE": (PARAMS, "re-indexed into the merged list"),
    # its own telemetry: forwarded as is (listed for the documentation; FORWARD is the default)
    "BATTERY_STATUS": (FORWARD, "battery"),
    "GPS_RAW_INT": (FORWARD, "GPS fix, satellites"),
    "GPS2_RAW": (FORWARD, "second GPS"),
    "EKF_STATUS_REPORT": (FORWARD, "estimator health"),
    "VFR_HUD": (FORWARD, "ground speed, heading, throttle"),
    "RC_CHANNELS": (FORWARD, "the pilot's transmitter"),
    "SERVO_OUTPUT_RAW": (FORWARD, "motor outputs"),
    "RAW_IMU": (FORWARD, "sensors"),
    "SCALED_PRESSURE": (FORWARD, "sensors"),
    "POWER_STATUS": (FORWARD, "board power"),
    "MEMINFO": (FORWARD, "autopilot health"),
    "SYSTEM_TIME": (FORWARD, "GPS time"),
    "VIBRATION": (FORWARD, "autopilot health"),
    "AHRS2": (DROP, "a second attitude and position estimate would contradict the VFO's"),
    "AHRS3": (DROP, "as AHRS2"),
    "TIMESYNC": (DROP, "answered per link; a forwarded one would measure the wrong path"),
}
FIRMWARE_OWNED_PREFIXES: tuple[str, ...] = ("MISSION_",)  # its mission protocol: never shown

# ---- from a ground station -------------------------------------------------------------
STATION_RULES: dict[str, tuple[str, str]] = {
    "HEARTBEAT": (OWNED, "the station's presence for the service's FS_GCS; the autopilot "
                         "gets the service's companion heartbeat only, so one failsafe decides"),
    "SET_MODE": (OWNED, "mode is the service's"),
    "SET_POSITION_TARGET_LOCAL_NED": (DROP, "only the VFO controller drives the rover"),
    "SET_POSITION_TARGET_GLOBAL_INT": (DROP, "only the VFO controller drives the rover"),
    "SET_ATTITUDE_TARGET": (DROP, "only the VFO controller drives the rover"),
    "REQUEST_DATA_STREAM": (DROP, "would override the pose rates the service negotiated"),
    "MANUAL_CONTROL": (FORWARD_IDLE, "joystick driving, only while the service does not drive"),
    "RC_CHANNELS_OVERRIDE": (FORWARD_IDLE, "as MANUAL_CONTROL"),
    "PARAM_REQUEST_LIST": (PARAMS, "merged list"),
    "PARAM_REQUEST_READ": (PARAMS, "routed by name"),
    "PARAM_SET": (PARAMS, "routed by name"),
    "FILE_TRANSFER_PROTOCOL": (OWNED, "refused (MAVProxy falls back to the parameter list)"),
    "TIMESYNC": (DROP, "per link"),
    "LOG_REQUEST_LIST": (FORWARD_IDLE, "the autopilot's dataflash logs (heavy on the link)"),
    "LOG_REQUEST_DATA": (FORWARD_IDLE, "as LOG_REQUEST_LIST"),
}
STATION_OWNED_PREFIXES: tuple[str, ...] = ("MISSION_",)  # the VFO mission protocol

# COMMAND_LONG / COMMAND_INT by command id. Not listed: FORWARD.
COMMAND_RULES: dict[int, tuple[str, str]] = {
    mav.MAV_CMD_COMPONENT_ARM_DISARM: (OWNED, "arming: answered with what the autopilot did"),
    mav.MAV_CMD_DO_SET_MODE: (OWNED, "mode"),
    mav.MAV_CMD_MISSION_START: (OWNED, "the VFO mission"),
    mav.MAV_CMD_DO_SET_MISSION_CURRENT: (OWNED, "the VFO mission"),
    mav.MAV_CMD_DO_PAUSE_CONTINUE: (OWNED, "the VFO mission"),
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: (OWNED, "leaves the VFO mission: the service decides"),
    mav.MAV_CMD_DO_REPOSITION: (OWNED, "guided driving is the service's"),
    mav.MAV_CMD_DO_CHANGE_SPEED: (OWNED, "WP_SPEED is the VFO's"),
    mav.MAV_CMD_DO_SET_HOME: (OWNED, "the mission frame"),
    mav.MAV_CMD_GET_HOME_POSITION: (OWNED, "the mission frame"),
    mav.MAV_CMD_DO_FENCE_ENABLE: (OWNED, "the fence is the service's (FENCE_ENABLE)"),
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: (OWNED, "the service's capabilities"),
    mav.MAV_CMD_SET_MESSAGE_INTERVAL: (OWNED, "by the message in param1: those the service "
                                              "emits it answers, the autopilot's are forwarded"),
    mav.MAV_CMD_REQUEST_MESSAGE: (OWNED, "as SET_MESSAGE_INTERVAL (AUTOPILOT_VERSION is ours)"),
    mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: (FORWARD_IDLE, "rebooting the autopilot mid-mission "
                                                         "would stop it"),
    mav.MAV_CMD_PREFLIGHT_CALIBRATION: (FORWARD_IDLE, "the rover must be still"),
    mav.MAV_CMD_DO_MOTOR_TEST: (FORWARD_IDLE, "moves the wheels"),
    mav.MAV_CMD_DO_SET_SERVO: (FORWARD_IDLE, "may move the wheels"),
    mav.MAV_CMD_DO_FLIGHTTERMINATION: (FORWARD, "an emergency stop is always the pilot's"),
}
# Families by name: navigation and user way-point commands are mission items (driving is the
# VFO's); an id this dialect (ArduPilot's own) does not name is unknown to both sides.
COMMAND_OWNED_PREFIXES: tuple[str, ...] = ("MAV_CMD_NAV_", "MAV_CMD_WAYPOINT_USER_",
                                           "MAV_CMD_SPATIAL_USER_")
_COMMAND_NAMES: dict[int, str] = {k: e.name for k, e in mav.enums["MAV_CMD"].items()}
# SET_MESSAGE_INTERVAL / REQUEST_MESSAGE name a message in param1: those the service emits
# itself it answers; the others are the autopilot's and forwarded.
_STREAM_COMMANDS = (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_REQUEST_MESSAGE)


def _name_of(msg_id: int) -> str | None:
    cls = mav.mavlink_map.get(msg_id)
    return None if cls is None else str(cls.msgname)


def message_owner(msg_id: int) -> str:
    """OWNED for a message the service emits itself (or one that is its pose input), else
    FORWARD (the autopilot's)."""
    name = _name_of(msg_id)
    if name is None:
        return OWNED  # unknown id: answered UNSUPPORTED by the service
    action = FIRMWARE_RULES.get(name, (FORWARD, ""))[0]
    owned = action in (OWNED, MERGED) or name.startswith(FIRMWARE_OWNED_PREFIXES)
    return OWNED if owned or name in ("NAMED_VALUE_FLOAT", "STATUSTEXT") else FORWARD


def classify(msg: Any, source: str) -> str:
    """The action for `msg` (a pymavlink message) coming from `source` (FROM_FIRMWARE or
    FROM_STATION)."""
    name = str(msg.get_type())
    if source == FROM_FIRMWARE:
        if name.startswith(FIRMWARE_OWNED_PREFIXES):
            return OWNED
        return FIRMWARE_RULES.get(name, (FORWARD, ""))[0]
    if source != FROM_STATION:
        raise ValueError(f"unknown source {source!r}")
    if name == "BAD_DATA":
        return DROP
    if name in ("COMMAND_LONG", "COMMAND_INT"):
        cmd = int(msg.command)
        if cmd in _STREAM_COMMANDS:
            p1 = float(msg.param1)
            # a message id that is no integer: the service's own refusal answers it
            return message_owner(int(p1)) if p1.is_integer() else OWNED
        if cmd in COMMAND_RULES:
            return COMMAND_RULES[cmd][0]
        cname = _COMMAND_NAMES.get(cmd)
        if cname is None or cname.startswith(COMMAND_OWNED_PREFIXES):
            return OWNED  # answered by the service (UNSUPPORTED)
        return FORWARD
    if name.startswith(STATION_OWNED_PREFIXES):
        return OWNED
    return STATION_RULES.get(name, (FORWARD, ""))[0]


def table() -> list[tuple[str, str, str, str]]:
    """(source, message or command, action, why): the rules as rows, for the docs."""
    rows = [(FROM_FIRMWARE, n, a, w) for n, (a, w) in FIRMWARE_RULES.items()]
    rows += [(FROM_FIRMWARE, p + "*", OWNED, "its mission protocol") for p in FIRMWARE_OWNED_PREFIXES]
    rows += [(FROM_STATION, n, a, w) for n, (a, w) in STATION_RULES.items()]
    rows += [(FROM_STATION, p + "*", OWNED, "the VFO mission protocol")
             for p in STATION_OWNED_PREFIXES]
    for cmd, (a, w) in COMMAND_RULES.items():
        entry = mav.enums["MAV_CMD"].get(cmd)
        rows.append((FROM_STATION, entry.name if entry else str(cmd), a, w))
    rows += [(FROM_STATION, p + "*", OWNED, "mission items: driving is the VFO's")
             for p in COMMAND_OWNED_PREFIXES]
    rows.append((FROM_STATION, "(a command id the dialect does not name)", OWNED,
                 "unknown to both: the service answers UNSUPPORTED"))
    rows.append((FROM_STATION, "(any other command)", FORWARD, "the autopilot's"))
    rows.append((FROM_STATION, "(any other message)", FORWARD, "the autopilot's"))
    rows.append((FROM_FIRMWARE, "(any other message)", FORWARD, "its telemetry"))
    return rows


def markdown() -> str:
    """`table()` as the Markdown table docs/design.md carries (a unit test keeps them equal;
    regenerate with `python3 -c "from vfo_rt.mavlink import routing; print(routing.markdown())"`)."""
    lines = ["| from | message / command | action | why |", "|---|---|---|---|"]
    for source, what, action, why in table():
        lines.append(f"| {source} | `{what}` | {action} | {why.replace('|', '/')} |")
    return "\n".join(lines) + "\n"
