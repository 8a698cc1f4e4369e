"""The wall-clock tick's read: one select(0) over the links' fds, then a read only where
something is readable (or due), with real sockets on 127.0.0.1."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.io.clock import SimClock
from vfo_rt.io.links import Link, open_link
from vfo_rt.service.service import Service, ServiceConfig


@pytest.fixture
def rig() -> Iterator[tuple[Service, Link, Link, list[str]]]:
    fw_server = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    vehicle = open_link(f"tcp:127.0.0.1:{fw_server.local_address[1]}", source_system=1,
                        source_component=191)
    gcs_in = open_link("udpin:127.0.0.1:0", source_system=1, source_component=191)
    gcs = open_link(f"udpout:127.0.0.1:{gcs_in.local_address[1]}", source_system=255,
                    source_component=190)
    clock = SimClock(10.0)
    svc = Service(ServiceConfig(), vehicle, [gcs_in], clock=clock, wall=clock)
    reads: list[str] = []
    for name, link in (("vehicle", vehicle), ("gcs", gcs_in)):
        real = link._poll

        def counted(*a: Any, _real: Any = real, _name: str = name) -> None:
            reads.append(_name)
            _real(*a)
        link._poll = counted  # type: ignore[method-assign]
    end = time.monotonic() + 2.0
    while not (vehicle.connected and fw_server.connected) and time.monotonic() < end:
        fw_server.poll(time.monotonic())
        vehicle.poll(time.monotonic())
        time.sleep(0.002)
    try:
        yield svc, fw_server, gcs, reads
    finally:
        svc.close()
        for link in (fw_server, gcs):
            link.close()


def _tick(svc: Service) -> None:
    svc.wall.advance(0.01)  # type: ignore[attr-defined]
    svc.tick(svc.wall.now(), svc.wall.now())


def test_an_idle_tick_reads_no_link_and_a_tick_after_data_reads_it(rig) -> None:
    svc, fw, gcs, reads = rig
    gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
    time.sleep(0.05)
    _tick(svc)  # the ground station's datagram: read, the station heard
    assert "gcs" in reads and svc.gcs[0].connected
    reads.clear()
    for _ in range(3):
        _tick(svc)
    assert reads == []  # nothing readable and nothing due: no read syscall on either link
    fw.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER,
                                          mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
    time.sleep(0.05)
    _tick(svc)
    assert reads == ["vehicle"]  # the firmware's frame is read at the next tick
    assert svc.vehicle.stats.rx_msgs == 1
