"""The service driving the simulator over a serial line: two pty pairs whose master ends a
thread here joins, like a null-modem cable (each process opens a slave device path). SimA
in lockstep over it must pass its way-points at the paper's times."""

from __future__ import annotations

import errno
import os
import re
import select
import threading
import tty
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.paper import set_paper_params, tables
from vfo_rt.cli.mission_client import upload
from vfo_rt.mavlink import modes
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim_serial


class NullModem:
    """Copies bytes both ways between the masters of two ptys until stopped. Bytes a full
    tty buffer will not take are dropped, as a UART would: MAVLink resynchronises."""

    def __init__(self) -> None:
        self._fds: list[int] = []
        ends = []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo or line editing before a process configures it
            os.set_blocking(master, False)
            self._fds += [master, slave]  # the slave stays open here: no EIO while unopened
            ends.append((master, os.ttyname(slave)))
        (self._a, self.path_a), (self._b, self.path_b) = ends
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        peer = {self._a: self._b, self._b: self._a}
        while True:
            ready, _, _ = select.select([self._a, self._b, self._stop_r], [], [])
            if self._stop_r in ready:
                return
            for fd in ready:
                try:
                    data = os.read(fd, 65536)
                except OSError as e:  # EIO: nobody has the slave open right now
                    if e.errno not in (errno.EIO, errno.EAGAIN):
                        raise
                    continue
                try:
                    os.write(peer[fd], data)
                except BlockingIOError:
                    pass

    def close(self) -> None:
        os.write(self._stop_w, b"x")
        self._thread.join(5)
        for fd in (*self._fds, self._stop_r, self._stop_w):
            os.close(fd)


@pytest.fixture
def modem() -> Iterator[NullModem]:
    m = NullModem()
    try:
        yield m
    finally:
        m.close()


def test_sim_a_in_lockstep_over_a_serial_line(modem):
    procs = Harness()
    gcs = None
    try:
        start_sim_serial(procs, modem.path_a, "--lockstep", "--start", "0,-4,3.5")
        _svc, gport = start_service(procs, modem.path_b, "--clock", "vehicle", "--rate-hz", "100",
                                    "--no-state")
        gcs = GroundStation(gport)
        gcs.wait_heartbeat()
        set_paper_params(gcs)
        assert gcs.set_param("VFO_PROFILE", 0).param_value == 0
        items = read_mission_file(builtin_mission("simA"))
        upload(gcs.conn, items)
        assert gcs.arm().result == mav.MAV_RESULT_ACCEPTED
        assert gcs.set_mode(modes.AUTO).result == mav.MAV_RESULT_ACCEPTED
        assert gcs.wait_text(r"Mission complete", timeout=60), gcs.statustexts
        times = {}
        for t in gcs.statustexts:
            if m := re.search(r"Reached waypoint #(\d+) at ([\d.]+) s", t):
                times[int(m.group(1))] = float(m.group(2))
        assert sorted(times) == [1, 2, 3, 4, 5]
        ref = tables()["SimA"]
        for i in (2, 3, 4):
            assert times[i] == pytest.approx(ref["segments"][str(i)]["tau"], abs=0.2)
        assert times[5] == pytest.approx(ref["tau_N"], abs=0.3)
    finally:
        if gcs is not None:
            gcs.close()
        procs.close()
