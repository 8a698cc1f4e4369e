"""Mission upload speed and the service's memory, against the real `vfo-rt run` process.

Upload: vfo_rt.mission_client.upload from this process over UDP loopback into `vfo-rt run`
(no firmware connected: its TCP client just retries), N items = home + N-1 local way-points.
Baseline: the same client uploading to `python -m tools.bench_mission responder PORT`, a bare
pymavlink vehicle side of the mission protocol (COUNT -> REQUEST_INT 0..N-1 -> ACK), nothing
else. Memory: VmRSS of the vfo-rt process idle and with a 10^4-item mission (the service's
maximum, home included: 9999 way-points), next to the bare responder's.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

from tools.bench_common import (
    BenchConfig,
    Result,
    Row,
    at_most,
    median,
    processes,
    vm_rss_kib,
)
from vfo_rt.testing import Harness, free_port, start_service

MAX_ITEMS = 10_000  # vfo_rt.mission_protocol.DEFAULT_MAX_ITEMS, home included


def mission_items(n: int) -> list[Any]:
    """Home + n-1 NAV_WAYPOINTs in local NED, 0.5 m apart along a zigzag."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from vfo_rt.mission.items import MissionItem

    local, wp = mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT
    items = [MissionItem(0, local, wp, x=0.0, y=0.0)]
    items += [MissionItem(i, local, wp, param2=0.05, x=0.5 * i, y=round(2 * math.sin(0.7 * i), 3))
              for i in range(1, n)]
    return items


def _connect(port: int) -> Any:
    from vfo_rt.cli import mission_client

    conn = mission_client.connect(f"udpout:127.0.0.1:{port}")
    if mission_client.wait_heartbeat(conn, 1, timeout_s=20.0) is None:
        conn.close()
        raise RuntimeError(f"no heartbeat on udp port {port}")
    return conn


def _upload_s(conn: Any, items: list[Any]) -> float:
    from vfo_rt.cli import mission_client

    t0 = time.perf_counter()
    mission_client.upload(conn, items)
    return time.perf_counter() - t0


def start_lonely_service(procs: Harness) -> tuple[Any, int]:
    """`vfo-rt run` with no firmware and a udpin ground-station port; returns (process, port)."""
    return start_service(procs, free_port(), "--no-state")


def start_responder(procs: Harness) -> tuple[Any, int]:
    port = free_port()
    p = procs.start(["-m", "tools.bench_mission", "responder", str(port)])
    return p, port


def bench_mission(cfg: BenchConfig) -> Result:
    sizes = [50, 200] if cfg.tiny else [500, 5000]
    repeats = 1 if cfg.tiny else (3 if cfg.quick else 7)
    res = Result()
    with processes() as procs:
        _svc, sport = start_lonely_service(procs)
        _resp, rport = start_responder(procs)
        svc_conn, resp_conn = _connect(sport), _connect(rport)
        try:
            for n in sizes:
                items = mission_items(n)
                got: dict[str, list[float]] = {"svc": [], "resp": []}
                for _ in range(repeats):
                    got["svc"].append(_upload_s(svc_conn, items))
                    got["resp"].append(_upload_s(resp_conn, items))
                ts, tr = median(got["svc"]), median(got["resp"])
                res.rows.append(Row(f"mission upload {n} items into vfo-rt, items/s", n / ts,
                                    "items/s", n / tr, "bare responder"))
                tgt = at_most(0.3, "<= 0.3 s") if n == 500 else None
                res.rows.append(Row(f"mission upload {n} items into vfo-rt, time", ts, "s",
                                    tr, "bare responder", tgt))
        finally:
            svc_conn.close()
            resp_conn.close()
    res.notes.append(f"mission upload: UDP loopback, MISSION_ITEM_INT, median of {repeats}")
    return res


def bench_memory(cfg: BenchConfig) -> Result:
    n = 200 if cfg.tiny else MAX_ITEMS
    with processes() as procs:
        svc, sport = start_lonely_service(procs)
        resp, rport = start_responder(procs)
        svc_conn, resp_conn = _connect(sport), _connect(rport)
        try:
            time.sleep(0.5 if cfg.tiny else 2.0)  # past start-up
            idle, base = vm_rss_kib(svc.pid), vm_rss_kib(resp.pid)
            items = mission_items(n)
            _upload_s(svc_conn, items)
            _upload_s(resp_conn, items)
            time.sleep(0.2 if cfg.tiny else 1.0)
            loaded, base_loaded = vm_rss_kib(svc.pid), vm_rss_kib(resp.pid)
        finally:
            svc_conn.close()
            resp_conn.close()
    mib = 1.0 / 1024
    res = Result([
        Row("vfo-rt RSS idle", idle, "MiB", base, "bare responder", scale=mib),
        Row(f"vfo-rt RSS with a {n}-item mission", loaded, "MiB", idle, "vfo-rt idle",
            scale=mib),
    ])
    res.notes.append(f"memory: VmRSS; bare responder holding the same {n} items: "
                     f"{base_loaded * mib:.1f} MiB; vfo-rt grew {(loaded - idle) / n * 1024:.0f}"
                     f" B per item")
    return res


# --- the bare responder ----------------------------------------------------------------------
def responder(port: int) -> None:
    """Vehicle side of a mission upload and nothing else: heartbeat once a second, ask for every
    item in order with MISSION_REQUEST_INT, keep them, acknowledge the last one."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from vfo_rt.cli import mission_client

    # mission_client.connect: a mavutil connection speaking MAVLink 2, as the client's is.
    conn = mission_client.connect(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    items: list[Any] = []
    count = 0
    beat = 0.0
    while True:
        now = time.monotonic()
        if now >= beat:
            beat = now + 1.0
            conn.mav.heartbeat_send(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                    0, 0, mav.MAV_STATE_STANDBY)
        m = conn.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        t = m.get_type()
        src = m.get_srcSystem(), m.get_srcComponent()
        if t == "MISSION_COUNT":
            count, items = int(m.count), []
            conn.mav.mission_request_int_send(*src, 0, mav.MAV_MISSION_TYPE_MISSION)
        elif t == "MISSION_ITEM_INT" and int(m.seq) == len(items) < count:
            items.append(m)
            if len(items) < count:
                conn.mav.mission_request_int_send(*src, len(items), mav.MAV_MISSION_TYPE_MISSION)
            else:
                conn.mav.mission_ack_send(*src, mav.MAV_MISSION_ACCEPTED,
                                          mav.MAV_MISSION_TYPE_MISSION)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_mission")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("responder", help="run the bare mission responder on udpin PORT")
    r.add_argument("port", type=int)
    a = ap.parse_args(argv)
    if a.cmd == "responder":
        try:
            responder(a.port)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
