"""The wall-clock tick's read: one select(0) over the links' fds, then a read only where
something is readable (or due); after the loop's wait on the other links, the stamped link
alone. Real sockets on 127.0.0.1."""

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


def test_a_tick_after_the_loops_wait_reads_the_stamped_link_alone(rig) -> None:
    """waited=True (the wall-clock loop has read the other links as their data came): no
    select(); the firmware's link is read, a datagram that came meanwhile waits for the next
    read of its link."""
    svc, fw, gcs, reads = rig
    assert svc.stamped_fd() == svc.vehicle.fileno() is not None
    _tick(svc)  # the links' first reads (a first poll always reads)
    reads.clear()
    gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
    fw.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER,
                                          mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3))
    time.sleep(0.05)
    svc.wall.advance(0.01)  # type: ignore[attr-defined]
    svc.tick(svc.wall.now(), svc.wall.now(), waited=True)
    assert reads == ["vehicle"] and svc.vehicle.stats.rx_msgs == 1
    assert not svc.gcs[0].connected
    reads.clear()
    _tick(svc)  # a tick that looks: the datagram is there
    assert reads == ["gcs"] and svc.gcs[0].connected


def test_the_fds_kept_between_ticks_follow_a_lost_and_new_connection(rig) -> None:
    """fds()/stamped_fd() are worked out again only when a link's fd may have changed: the
    firmware's TCP connection dropping, coming back on a new socket, a link closing."""
    svc, fw, _gcs, _reads = rig
    v = svc.vehicle
    first = v.fileno()
    assert first in svc.fds() and svc.stamped_fd() == first
    assert svc.fds() is svc.fds()  # kept, not rebuilt, while nothing changed
    port = fw.local_address[1]  # the tcpin link the firmware side listens on
    fw.close()  # the firmware side goes away: the client sees EOF at its next read
    end = time.monotonic() + 2.0
    while v.fileno() is not None and time.monotonic() < end:
        _tick(svc)
        time.sleep(0.002)
    assert v.fileno() is None
    assert svc.fds() == [svc.gcs[0].fileno()] and svc.stamped_fd() is None
    server = open_link(f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        end = time.monotonic() + 5.0
        while v.fileno() is None and time.monotonic() < end:
            svc.wall.advance(0.1)  # type: ignore[attr-defined]
            svc.tick(svc.wall.now(), svc.wall.now())  # the reconnect is paced by this clock
            server.poll(time.monotonic())
            time.sleep(0.01)
        assert v.fileno() is not None
        assert svc.fds() == [v.fileno(), svc.gcs[0].fileno()]
        assert svc.stamped_fd() == v.fileno()
    finally:
        server.close()
    gcs_fd = svc.gcs[0].fileno()
    svc.gcs[0].close()
    assert gcs_fd not in svc.fds() and svc.fds() == [v.fileno()]

