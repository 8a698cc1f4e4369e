"""The path (and what else it holds) of a MAVProxy-style .tlog, as a trace for the plots."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

Trace = dict[str, list[Any]]


def _yaw_from_quaternion(q: Sequence[float]) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def trace_from_tlog(path: str | Path, armed_only: bool = False) -> Trace:
    """Path (t, theta, x, y) from a .tlog; u1, u2 from the setpoints the service sent, and
    `segment` from MISSION_ITEM_REACHED where those are in the log. With `armed_only`, only
    the samples logged while the vehicle's HEARTBEAT said armed (the whole log if it never
    did): a log mostly of waiting then plots the drive.

    Time is the firmware's boot time (the messages' own stamps), so runs with --speedup or
    --lockstep plot against simulated time, relative to the first pose sample. ODOMETRY is used
    when present (what the controller saw); else LOCAL_POSITION_NED paired with ATTITUDE.
    Messages repeated by several senders carry the same stamp and are merged."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path))
    odom: dict[int, tuple[float, float, float]] = {}
    lpn: dict[int, tuple[float, float]] = {}
    att: dict[int, float] = {}
    setp: dict[int, tuple[float, float]] = {}
    reached: list[tuple[float, int]] = []  # (wall time, seq)
    wall_of_ms: list[tuple[float, int]] = []  # (wall time, boot ms): to place the reached ones
    armed: list[tuple[float, bool]] = []  # (wall time, the vehicle's HEARTBEAT says armed)
    types = ["ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE", "SET_POSITION_TARGET_LOCAL_NED",
             "MISSION_ITEM_REACHED", "HEARTBEAT"]
    try:
        while True:
            m = mlog.recv_match(type=types)
            if m is None:
                break
            t = m.get_type()
            if t == "ODOMETRY" and m.frame_id == mavutil.mavlink.MAV_FRAME_LOCAL_NED:
                ms = int(m.time_usec // 1000)
                odom[ms] = (_yaw_from_quaternion(m.q), float(m.x), float(m.y))
                wall_of_ms.append((m._timestamp, ms))
            elif t == "LOCAL_POSITION_NED":
                lpn[int(m.time_boot_ms)] = (float(m.x), float(m.y))
                wall_of_ms.append((m._timestamp, int(m.time_boot_ms)))
            elif t == "ATTITUDE":
                att[int(m.time_boot_ms)] = float(m.yaw)
            elif t == "SET_POSITION_TARGET_LOCAL_NED":
                setp[int(m.time_boot_ms)] = (float(m.yaw_rate), float(m.vx))
            elif t == "MISSION_ITEM_REACHED":
                reached.append((m._timestamp, int(m.seq)))
            elif t == "HEARTBEAT" and m.type != mavutil.mavlink.MAV_TYPE_GCS:
                flag = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                armed.append((m._timestamp, bool(m.base_mode & flag)))
    finally:
        mlog.close()

    samples = sorted(odom.items()) if odom else _pair_with_attitude(lpn, att)
    if armed_only and any(a for _, a in armed):
        samples = _while_armed(samples, sorted(wall_of_ms), sorted(armed))
    tr: Trace = {"t": [], "theta": [], "x": [], "y": []}
    if not samples:
        return tr
    t0 = samples[0][0]
    for ms, (th, x, y) in samples:
        tr["t"].append((ms - t0) * 1e-3)
        tr["theta"].append(th)
        tr["x"].append(x)
        tr["y"].append(y)
    if setp:  # the command answering each sample; 0 where none was sent (not armed)
        tr["u1"] = [setp.get(ms, (0.0, 0.0))[0] for ms, _ in samples]
        tr["u2"] = [setp.get(ms, (0.0, 0.0))[1] for ms, _ in samples]
    if reached:
        tr["segment"] = _segments_from_reached(samples, reached, sorted(wall_of_ms))
    return tr


def _while_armed(samples: list[tuple[int, Any]], wall_of_ms: list[tuple[float, int]],
                 armed: list[tuple[float, bool]]) -> list[tuple[int, Any]]:
    """The samples logged between an armed HEARTBEAT and the next disarmed one."""
    import bisect

    wall_at: dict[int, float] = {}
    for wall, ms in wall_of_ms:
        wall_at.setdefault(ms, wall)
    walls = [w for w, _ in armed]
    out = []
    for ms, value in samples:
        wall = wall_at.get(ms)
        k = -1 if wall is None else bisect.bisect_right(walls, wall) - 1
        if k >= 0 and armed[k][1]:
            out.append((ms, value))
    return out


def _pair_with_attitude(lpn: dict[int, tuple[float, float]], att: dict[int, float],
                        max_gap_ms: int = 200) -> list[tuple[int, tuple[float, float, float]]]:
    """Each position with the nearest-in-time yaw. A firmware need not stamp the two messages
    alike (ArduPilot doesn't); vfo-sim does, and then the pairing is exact."""
    import bisect

    att_ms = sorted(att)
    out = []
    for ms, (x, y) in sorted(lpn.items()):
        k = bisect.bisect_left(att_ms, ms)
        near = [a for a in att_ms[max(0, k - 1):k + 1] if abs(a - ms) <= max_gap_ms]
        if near:
            a = min(near, key=lambda a: abs(a - ms))
            out.append((ms, (att[a], x, y)))
    return out


def _segments_from_reached(samples: list[tuple[int, Any]], reached: list[tuple[float, int]],
                           wall_of_ms: list[tuple[float, int]]) -> list[int]:
    """Active way-point index per sample: 1 + the number of distinct way-points reached so far.
    A reached report carries wall time only; it is placed at the latest pose stamp seen by
    then. Duplicates (one copy per ground-station link) count once."""
    import bisect

    walls = [w for w, _ in wall_of_ms]
    switch_ms: list[int] = []
    seen: set[int] = set()
    for wall, seq in sorted(reached):
        if seq in seen:
            continue
        seen.add(seq)
        k = bisect.bisect_right(walls, wall) - 1
        switch_ms.append(wall_of_ms[k][1] if k >= 0 else -1)
    switch_ms.sort()
    return [1 + bisect.bisect_right(switch_ms, ms) for ms, _ in samples]
