"""WallClock against real time: only "not early" is asserted (never an upper bound that a
busy CI machine could break)."""

from __future__ import annotations

import socket

from vfo_rt.io.clock import WallClock


def test_wall_clock_sleep_until_never_returns_early() -> None:
    c = WallClock()
    for dt in (0.0, 0.0001, 0.001, 0.003):
        target = c.now() + dt
        c.sleep_until(target)
        assert c.now() >= target
    past = c.now() - 1.0
    c.sleep_until(past)  # already late: returns without sleeping
    assert c.now() >= past


def test_wall_clock_wait_readable() -> None:
    c = WallClock()
    a, b = socket.socketpair()
    try:
        target = c.now() + 0.003
        assert c.wait_readable([a.fileno()], target) == []  # nothing came: waits the full time
        assert c.now() >= target
        b.send(b"x")
        far = c.now() + 5.0
        assert c.wait_readable([a.fileno()], far) == [a.fileno()]  # returns early with the fd
        assert c.now() < far
        target = c.now() + 0.001
        assert c.wait_readable([], target) == [] and c.now() >= target
    finally:
        a.close()
        b.close()
