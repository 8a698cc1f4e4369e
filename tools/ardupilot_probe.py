"""Probe ArduPilot Rover SITL the way the service meets it; prints the facts as JSON.

Run from the repo root: `PYTHONPATH=. python3 tools/ardupilot_probe.py [--speedup 10]`.
Starts the SITL through vfo_rt.testing.ardupilot (scratch dir, -w, rover-skid, free instance),
connects on 127.0.0.1 only, and stops it at the end. Findings go to docs/ardupilot-notes.md.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.testing import ardupilot as ap

facts: dict[str, Any] = {}
texts: list[tuple[float, str]] = []


def pump(c: Any, until_s: float, want: str | None = None, cond: Any = None) -> Any:
    while time.monotonic() < until_s:
        m = c.recv_match(blocking=True, timeout=0.05)
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append((round(time.monotonic() - T0, 3), m.text))
        if want and m.get_type() == want and (cond is None or cond(m)):
            return m
    return None


def command(c: Any, cmd: int, *p: float, wait_s: float = 2.0) -> Any:
    p = tuple(p) + (0.0,) * (7 - len(p))
    c.mav.command_long_send(1, 1, cmd, 0, *p)
    return pump(c, time.monotonic() + wait_s, "COMMAND_ACK", lambda m: m.command == cmd)


def rates(c: Any, wall_s: float) -> dict[str, Any]:
    seen: dict[str, list[tuple[float, int]]] = {}
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        m = c.recv_match(blocking=True, timeout=0.05)
        if m is None:
            continue
        if m.get_type() == "STATUSTEXT":
            texts.append((round(time.monotonic() - T0, 3), m.text))
        if m.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY", "GLOBAL_POSITION_INT"):
            tb = m.time_usec // 1000 if m.get_type() == "ODOMETRY" else m.time_boot_ms
            seen.setdefault(m.get_type(), []).append((time.monotonic(), tb))
    out = {}
    for k, v in seen.items():
        if len(v) > 2:
            dw, db = v[-1][0] - v[0][0], (v[-1][1] - v[0][1]) / 1000
            out[k] = {"wall_hz": round((len(v) - 1) / dw, 1), "boot_hz": round((len(v) - 1) / db, 1),
                      "boot_per_wall": round(db / dw, 2)}
    return out


def main() -> None:
    global T0
    ap_ = argparse.ArgumentParser()
    ap_.add_argument("--speedup", type=float, default=10)
    a = ap_.parse_args()
    with ap.running(speedup=a.speedup) as s:
        T0 = time.monotonic()
        c = mavutil.mavlink_connection(s.url, source_system=245, source_component=191)
        hb = c.wait_heartbeat(timeout=10)
        facts["heartbeat_first"] = hb.to_dict()
        facts["default_rates"] = rates(c, 2.0)
        m = None
        c.mav.param_request_read_send(1, 1, b"SCHED_LOOP_RATE", -1)
        m = pump(c, time.monotonic() + 2, "PARAM_VALUE", lambda m: m.param_id == "SCHED_LOOP_RATE")
        facts["SCHED_LOOP_RATE"] = m and {"value": m.param_value, "param_count": m.param_count,
                                           "index": m.param_index, "type": m.param_type}
        acks = {}
        for name, mid in (("ODOMETRY", 331), ("LOCAL_POSITION_NED", 32), ("ATTITUDE", 30)):
            for hz in (50, 40, 25):
                r = command(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz)
                acks[f"{name}@{hz}"] = r and r.result
        for us in (24000, 24999, 25000):
            r = command(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 32, us)
            acks[f"LOCAL_POSITION_NED@{us}us"] = r and r.result
        r = command(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 25000)
        facts["set_interval_acks"] = acks
        facts["rates_after_40hz"] = rates(c, 2.0)
        r = command(c, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        facts["request_gps_origin_ack"] = r and r.result
        # Arming: try every 0.5 s wall.
        arm = []
        t_arm0 = time.monotonic()
        armed_at = None
        while time.monotonic() - t_arm0 < 60:
            r = command(c, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait_s=1.0)
            hbm = pump(c, time.monotonic() + 0.5, "HEARTBEAT", lambda m: m.get_srcComponent() == 1)
            arm.append((round(time.monotonic() - T0, 2), r and r.result))
            if hbm and hbm.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                armed_at = time.monotonic() - T0
                facts["armed_heartbeat"] = hbm.to_dict()
                break
        facts["arm_attempts"] = arm
        facts["armed_after_wall_s"] = armed_at and round(armed_at, 2)
        # Modes.
        r = command(c, mav.MAV_CMD_DO_SET_MODE, 1, 15)
        facts["do_set_mode_guided_ack"] = r and r.result
        c.mav.set_mode_send(1, 1, 15)
        r = pump(c, time.monotonic() + 2, "COMMAND_ACK", lambda m: m.command == 11)
        facts["set_mode_msg_ack"] = r and r.to_dict()
        hbm = pump(c, time.monotonic() + 2, "HEARTBEAT", lambda m: m.get_srcComponent() == 1)
        facts["guided_heartbeat"] = hbm and hbm.to_dict()
        # Setpoints: vx 0.5 m/s for 4 s boot time, then yaw rate 0.5 rad/s for 4 s.
        track = []
        for vx, wz, dur_s in ((0.5, 0.0, 4.0), (0.5, 0.5, 4.0)):
            lp = pump(c, time.monotonic() + 2, "LOCAL_POSITION_NED")
            t_end = lp.time_boot_ms + dur_s * 1000
            att = None
            while True:
                m = pump(c, time.monotonic() + 2, None) if False else c.recv_match(
                    type=["LOCAL_POSITION_NED", "ATTITUDE"], blocking=True, timeout=2)
                if m is None:
                    break
                if m.get_type() == "ATTITUDE":
                    att = m
                    continue
                c.mav.set_position_target_local_ned_send(m.time_boot_ms, 1, 1,
                    mav.MAV_FRAME_BODY_NED, 0x05E7, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, wz)
                track.append((m.time_boot_ms, round(m.x, 3), round(m.y, 3),
                              round(att.yaw, 3) if att else None,
                              round(math.hypot(m.vx, m.vy), 3)))
                if m.time_boot_ms >= t_end:
                    break
        facts["setpoint_track_every_20th"] = track[::20] + track[-1:]
        # Stop sending: how long until it stops (GUID_TIMEOUT)?
        t_stop0 = track[-1][0]
        stop = None
        while True:
            m = c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=2)
            if m is None or m.time_boot_ms - t_stop0 > 8000:
                break
            if math.hypot(m.vx, m.vy) < 0.02 and stop is None:
                stop = (m.time_boot_ms - t_stop0, round(math.hypot(m.x - track[-1][1],
                                                                   m.y - track[-1][2]), 3))
        facts["stop_after_last_setpoint_ms_m"] = stop
        # Parameter list.
        c.mav.param_request_list_send(1, 1)
        t_p0 = time.monotonic()
        idx: set[int] = set()
        count = None
        last = t_p0
        while time.monotonic() - t_p0 < 60:
            m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
            if m is None:
                break
            count = m.param_count
            idx.add(m.param_index)
            last = time.monotonic()
            if len(idx) >= count:
                break
        facts["param_list"] = {"param_count": count, "received": len(idx),
                               "wall_s": round(last - t_p0, 2)}
        facts["statustexts"] = texts
    print(json.dumps(facts, indent=1, default=str))


T0 = 0.0
if __name__ == "__main__":
    main()
