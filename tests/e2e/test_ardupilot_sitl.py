"""End to end against ArduPilot Rover's real SITL (../shared/ardupilot, or $VFO_RT_ARDUPILOT).

Phase 1: `vfo-rt run --vehicle tcp:...` negotiates the pose streams the autopilot grants (40 Hz
at SCHED_LOOP_RATE 50, not the 50 Hz it asks for, ODOMETRY not available) and tells the ground
station the rate, without a request storm. The service talks to the SITL through a loopback
relay here that counts the COMMAND_LONGs it sends.
"""

from __future__ import annotations

import re
import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.testing import GroundStation, Harness, ardupilot, start_service

pytestmark = pytest.mark.skipif(ardupilot.skip_reason() is not None,
                                reason=ardupilot.skip_reason() or "")
SPEEDUP = 10


class CountingRelay:
    """One TCP client (the service) <-> the SITL; counts the commands the client sends."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.commands: Counter[tuple[int, int]] = Counter()  # (command, param1)
        self.param_reads: list[str] = []
        self.log: list[tuple[float, int, int, float]] = []
        self._parser = mav.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _count(self, data: bytes) -> None:
        for m in self._parser.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_LONG":
                self.commands[(m.command, int(m.param1))] += 1
                self.log.append((round(time.monotonic(), 3), m.command, int(m.param1), m.param2))
            elif m.get_type() == "PARAM_REQUEST_READ":
                self.param_reads.append(m.param_id)

    def _run(self) -> None:
        self.server.settimeout(0.1)
        client = None
        while client is None and not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
        if client is None:
            return
        upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=5)
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([client, upstream], [], [], 0.1)
                for s in ready:
                    data = s.recv(65536)
                    if not data:
                        return
                    if s is client:
                        self._count(data)
                        upstream.sendall(data)
                    else:
                        client.sendall(data)
        except OSError:
            return  # one side went away (the service stopped first): the relay ends
        finally:
            client.close()
            upstream.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.server.close()

    def total(self) -> int:
        return sum(self.commands.values())


@pytest.fixture
def sitl() -> Iterator[ardupilot.Sitl]:
    with ardupilot.running(speedup=SPEEDUP) as s:
        yield s


def test_service_negotiates_the_rate_ardupilot_grants_without_a_storm(sitl, tmp_path):
    relay = CountingRelay(sitl.port)
    procs = Harness()
    gcs = None
    try:
        _, gcs_port = start_service(procs, relay.port, "--no-state")
        gcs = GroundStation(gcs_port)
        gcs.wait_heartbeat()
        hit = gcs.wait_text(r"Pose (\d+) Hz via (\S+)", timeout=30)
        assert hit is not None, f"no rate announced; texts: {gcs.statustexts[-10:]}"
        assert int(hit.group(1)) == 40 and hit.group(2) == "LPN+ATTITUDE"
        assert gcs.wait_text(r"SCHED_LOOP_RATE>=63 \(now 50\)", timeout=5)
        t_announced = time.monotonic()
        while time.monotonic() - t_announced < 10:  # 100 s of autopilot time
            gcs.recv(["HEARTBEAT"], timeout=0.5)
        smi = {p1: n for (cmd, p1), n in relay.commands.items()
               if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL}
        # 50 Hz and 40 Hz for each pose stream, ODOMETRY once, GLOBAL_POSITION_INT once
        assert smi[mav.MAVLINK_MSG_ID_ODOMETRY] == 1
        assert smi[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 2
        assert smi[mav.MAVLINK_MSG_ID_ATTITUDE] == 2
        # read once at most: the parameter merge's fetch of the whole list usually brings it
        # first (the announcement above says the value was learnt either way)
        assert relay.param_reads.count("SCHED_LOOP_RATE") <= 1
        assert relay.total() <= 12, relay.commands  # was 5 a second, forever
        assert not any(re.search("Odometry lost", t) for t in gcs.statustexts)
    finally:
        if gcs is not None:
            gcs.close()
        procs.close()
        relay.close()
