"""Kernel receive time stamps on the firmware's TCP link: the wall-clock loop reads the
firmware's samples in the tick instead of waking up for each, and still knows when they came
(real sockets on 127.0.0.1, the real vfo-sim)."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import WallClock
from vfo_rt.io.links import open_link

pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux stamps")]


def test_a_tcp_read_carries_the_kernels_arrival_time() -> None:
    server = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    link = open_link(f"tcp:127.0.0.1:{server.local_address[1]}", source_system=1,
                     source_component=191)
    try:
        end = time.monotonic() + 2.0
        while not (link.connected and server.connected) and time.monotonic() < end:
            server.poll(time.monotonic())
            link.poll(time.monotonic())
            time.sleep(0.002)
        assert link.arrival_stamps and link.rx_stamp_s is None
        for _ in range(3):
            sent = time.monotonic()
            server.send(mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
            time.sleep(0.05)
            read = time.monotonic()
            assert len(link.poll(read)) == 1
            assert link.rx_stamp_s is not None
            # when it came, not when it was read 50 ms later
            assert sent - 0.001 <= link.rx_stamp_s <= sent + 0.02 < read - 0.02
    finally:
        link.close()
        server.close()


def test_stamps_can_be_turned_off_and_on_again() -> None:
    """The vehicle-clock loop reads on arrival and turns them off: plain reads, no stamp."""
    server = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    link = open_link(f"tcp:127.0.0.1:{server.local_address[1]}", source_system=1,
                     source_component=191)
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER,
                                       mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
    try:
        link.set_arrival_stamps(False)
        end = time.monotonic() + 2.0
        while not (link.connected and server.connected) and time.monotonic() < end:
            server.poll(time.monotonic())
            link.poll(time.monotonic())
            time.sleep(0.002)
        assert link.connected and not link.arrival_stamps
        server.send(hb)
        time.sleep(0.02)
        assert len(link.poll(time.monotonic())) == 1 and link.rx_stamp_s is None
        link.set_arrival_stamps(True)
        assert link.arrival_stamps
        sent = time.monotonic()
        server.send(hb)
        time.sleep(0.02)
        assert len(link.poll(time.monotonic())) == 1
        assert link.rx_stamp_s is not None and sent - 0.001 <= link.rx_stamp_s <= sent + 0.015
    finally:
        link.close()
        server.close()


class _CountingClock(WallClock):
    """The real clock, counting the waits that ended because a given fd became readable."""

    def __init__(self) -> None:
        super().__init__()
        self.watch: int | None = None
        self.woken_by: dict[str, int] = {"watched": 0, "other": 0}

    def wait_readable(self, fds: Any, t_s: float) -> list[int]:
        ready = super().wait_readable(fds, t_s)
        if ready:
            self.woken_by["watched" if self.watch in ready else "other"] += 1
        return ready


def test_the_loop_does_not_wake_for_stamped_samples_and_stays_phase_locked() -> None:
    from tools.bench_common import processes
    from tools.bench_loop_runs import _rig, _run_for

    clock = _CountingClock()
    with processes() as procs, tempfile.TemporaryDirectory() as tmp:
        svc, sink = _rig(procs, 100.0, Path(tmp), wall=clock)
        try:
            assert svc.vehicle.arrival_stamps and svc.stamped_fd() == svc.vehicle.fileno()
            clock.watch = svc.vehicle.fileno()
            _run_for(svc, 1.0)  # the phase lock settles (50 samples, then every 10 ticks)
            svc.odom_age.clear()
            clock.woken_by.update(watched=0, other=0)
            seq, sent = svc.fw.odom_seq, svc.counters.setpoints
            _run_for(svc, 1.0)
            assert clock.woken_by["watched"] == 0  # ~100 samples came, none woke the loop
            assert svc.fw.odom_seq - seq >= 80 and svc.counters.setpoints - sent >= 80
            ages = sorted(svc.odom_age)
            # each tick acts on a sample about lead_s (1 ms) old: the stamps place the grid
            assert 0.0 < ages[len(ages) // 2] < 0.002, ages[len(ages) // 2]
        finally:
            svc.close()
            sink.close()
