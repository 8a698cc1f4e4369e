"""The lockstep floor: a bare two-process pymavlink exchange, nothing else.

Process A (the simulator's part) listens on TCP loopback, sends one ODOMETRY, waits for the
SET_POSITION_TARGET_LOCAL_NED that answers it, and repeats; process B (the service's part)
connects, decodes each ODOMETRY and answers one setpoint. The messages are built by the
simulator's and the service's own builders (firmware_sim.telemetry.odometry,
FirmwareSide.setpoint), so the fields are the same; decoding is pymavlink's parse_buffer as
the links use it. No scheduler, no telemetry, no logging: what the lockstep flight could reach
if both programs did nothing but this. One exchange = one 20 ms step at 50 Hz.

    python -m tools.bench_floor odometry N WARM CPU   # A: prints its port, then JSON
    python -m tools.bench_floor answer PORT WARM CPU  # B: prints JSON at EOF
CPU: a CPU number to pin to, or "-" to leave placement to the OS.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from typing import Any

from tools.bench_common import ROOT

STEP_MS = 20  # one exchange = one 50 Hz step
ODOMETRY_ID, SETPOINT_ID = 331, 84


def _pin(cpu: str) -> None:
    if cpu != "-":
        from vfo_rt.io.affinity import pin_process

        pin_process(frozenset({int(cpu)}))


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def odometry_side(n: int, warm: int, cpu: str) -> dict[str, float]:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from firmware_sim.telemetry import odometry
    from vfo_rt.core.sensor import Sample

    _pin(cpu)
    tx = mav.MAVLink(None, 1, 1)
    rx = mav.MAVLink(None, 1, 1)
    rx.robust_parsing = True
    srv = socket.create_server(("127.0.0.1", 0))
    print(srv.getsockname()[1], flush=True)
    srv.settimeout(20.0)
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.settimeout(20.0)
    t0 = c0 = 0.0
    for i in range(warm + n):
        if i == warm:
            t0, c0 = time.perf_counter(), _cpu_s()
        s = Sample(i * STEP_MS, 0.3 + 1e-4 * i, 1.0 + 1e-3 * i, -2.0, 0.4, 0.1)
        conn.sendall(odometry(s).pack(tx))
        got = False
        while not got:
            data = conn.recv(4096)
            if not data:
                raise RuntimeError("answer side closed")
            for m in rx.parse_buffer(data) or ():
                got = got or m.get_msgId() == SETPOINT_ID
    t1, c1 = time.perf_counter(), _cpu_s()
    conn.close()
    srv.close()
    return {"n": n, "wall_s": t1 - t0, "cpu_s": c1 - c0}


def answer_side(port: int, warm: int, cpu: str) -> dict[str, float]:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from vfo_rt.mavlink.firmware_side import FirmwareSide

    _pin(cpu)
    tx = mav.MAVLink(None, 1, 191)
    rx = mav.MAVLink(None, 1, 191)
    rx.robust_parsing = True
    fw = FirmwareSide(1)
    conn = socket.create_connection(("127.0.0.1", port), timeout=20.0)
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    c0, k = 0.0, 0
    while data := conn.recv(4096):
        for m in rx.parse_buffer(data) or ():
            if m.get_msgId() == ODOMETRY_ID:
                if k == warm:
                    c0 = _cpu_s()
                k += 1
                t_ms = m.time_usec // 1000
                conn.sendall(fw.setpoint(0.1, 0.4, t_ms).pack(tx))
    c1 = _cpu_s()
    conn.close()
    return {"n": k - warm, "cpu_s": c1 - c0}


def exchange(n: int, warm: int = 500, cpus: tuple[str, str] = ("-", "-")) -> dict[str, float]:
    """Run A and B as two processes (A on cpus[0], B on cpus[1]); exchanges per second and the
    CPU of each side per exchange."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p))
    cmd = [sys.executable, "-m", "tools.bench_floor"]
    a = subprocess.Popen([*cmd, "odometry", str(n), str(warm), cpus[0]], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, text=True)
    b = None
    try:
        assert a.stdout is not None
        port = a.stdout.readline().strip()
        b = subprocess.Popen([*cmd, "answer", port, str(warm), cpus[1]], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, text=True)
        out_a, _ = a.communicate(timeout=120)
        out_b, _ = b.communicate(timeout=30)
        if a.returncode or b.returncode:
            raise RuntimeError(f"floor exchange failed (exit {a.returncode}, {b.returncode})")
    finally:
        for p in (a, b):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    ra, rb = json.loads(out_a), json.loads(out_b)
    return {"per_s": ra["n"] / ra["wall_s"], "a_cpu_us": ra["cpu_s"] / ra["n"] * 1e6,
            "b_cpu_us": rb["cpu_s"] / max(1, rb["n"]) * 1e6, "wall_us": ra["wall_s"] / ra["n"] * 1e6}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out: Any
    if args[0] == "odometry":
        out = odometry_side(int(args[1]), int(args[2]), args[3])
    elif args[0] == "answer":
        out = answer_side(int(args[1]), int(args[2]), args[3])
    else:
        raise SystemExit(__doc__)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
