"""Clocks that drive a `Vehicle` over a `MavIO`: real time (optionally sped up) and lockstep.

Real time / speedup: physics steps of `physics_step_ms` on the millisecond grid, sim time kept
at K x wall time. At most `_MAX_BURST` steps run between two input polls, and a lag of more
than `_MAX_LAG_S` of wall time is dropped, not caught up, so a stall never turns into a burst.

Lockstep: the physics step is the ODOMETRY period (whole ms). After publishing a sample stamped
T ms (ODOMETRY time_usec = T*1000) the clock waits for a SET_POSITION_TARGET_LOCAL_NED with
time_boot_ms == T, then integrates one period with the command it carries and publishes the
next sample. If none comes within `lockstep_timeout_s` of wall time, it steps anyway, holding
the previous command (the guided timeout counts sim time, so it still fires). A tick that sent
no ODOMETRY (dropped sample, delay line filling, ODOMETRY disabled) is not waited on. A client
that connects is sent the awaited sample at once so it can answer it.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import TextIO

from firmware_sim.telemetry import MODE_GUIDED, MODE_NAMES
from firmware_sim.transport import MavIO
from firmware_sim.vehicle import Vehicle
from vfo_rt.io.gc_freeze import start_up_objects_frozen

_MAX_BURST = 20  # physics steps between input polls
_MAX_LAG_S = 0.1  # wall-time lag beyond which real-time mode drops the backlog
_POLL_S = 0.02  # longest single wait, so a stop request is seen quickly
_STATUS_EVERY_S = 1.0


@dataclass
class ClockConfig:
    lockstep: bool = False
    speedup: float = 1.0
    lockstep_timeout_s: float = 0.5
    physics_step_ms: int = 2  # real-time / speedup only
    duration_s: float | None = None  # stop after this much sim time
    hold_idle: bool = False  # lockstep: time stands still until armed in GUIDED


class Runner:
    def __init__(
        self,
        vehicle: Vehicle,
        io: MavIO,
        clock: ClockConfig,
        log: TextIO | None = None,
        status: TextIO | None = sys.stderr,
    ) -> None:
        if not (clock.speedup > 0 and math.isfinite(clock.speedup)):
            raise ValueError("speedup must be > 0")
        if clock.physics_step_ms < 1:
            raise ValueError("physics step must be >= 1 ms")
        self.v, self.io, self.clock = vehicle, io, clock
        self.log, self.status = log, status
        self.stopping = False
        self._inbox: deque = deque()
        self._end_ms = None if clock.duration_s is None else round(clock.duration_s * 1000.0)
        self._next_status = 0.0

    def stop(self) -> None:
        """Ask the loop to end (safe from a signal handler)."""
        self.stopping = True

    def run(self) -> int:
        if self.log is not None:
            self.log.write("t,theta,x,y,u1,u2\n")
            self._log_row()
        self.io.send(self.v.start())
        with start_up_objects_frozen():  # no 10 ms collection over them between two samples
            (self._run_lockstep if self.clock.lockstep else self._run_realtime)()
        return 0

    def _done(self) -> bool:
        return self.stopping or (self._end_ms is not None and self.v.now_ms >= self._end_ms)

    def _step(self, dt_ms: int) -> None:
        self.io.send(self.v.step(dt_ms))
        if self.log is not None:
            self._log_row()

    def _log_row(self) -> None:
        p = self.v.plant
        # repr round-trips floats exactly, so two logs compare bit for bit.
        row = (p.theta, p.x, p.y, p.u1, p.u2)
        self.log.write(f"{self.v.now_ms / 1000.0!r}," + ",".join(map(repr, row)) + "\n")

    def _pump(self, stop_on_release: bool = False) -> None:
        """Poll input and handle it; in lockstep stop right after the awaited setpoint."""
        msgs, joined = self.io.poll()
        self._inbox.extend(msgs)
        if self.clock.lockstep and joined:  # a newcomer gets the sample being waited on
            pending = self.v.pending_odometry()
            for peer in joined if pending is not None else ():
                self.io.send([pending], to=peer)
        while self._inbox:
            was_awaiting = self.v.awaiting_ms is not None
            self.io.send(self.v.handle(self._inbox.popleft()))
            if stop_on_release and was_awaiting and self.v.awaiting_ms is None:
                break  # step before handling what came after the answer
        self._status_line()

    def _run_realtime(self) -> None:
        step = self.clock.physics_step_ms
        ms_per_s = 1000.0 * self.clock.speedup
        wall0, sim0 = time.monotonic(), self.v.now_ms
        while not self._done():
            self._pump()
            lag_ms = sim0 + (time.monotonic() - wall0) * ms_per_s - self.v.now_ms
            if lag_ms > _MAX_LAG_S * ms_per_s + step:
                wall0, sim0 = time.monotonic(), self.v.now_ms  # drop the backlog
                lag_ms = 0.0
            for _ in range(min(_MAX_BURST, int(lag_ms // step))):
                self._step(step)
                if self._done():
                    return
            next_wall = wall0 + (self.v.now_ms + step - sim0) / ms_per_s
            self.io.wait(min(_POLL_S, next_wall - time.monotonic()))

    def _run_lockstep(self) -> None:
        while not self._done():
            deadline = time.monotonic() + self.clock.lockstep_timeout_s
            # A sample just went out: its answer is seldom back yet (and select() below returns
            # at once if it is), so read first only for what is owed (messages left from the
            # last pump, an unsent frame tail) or when no answer is awaited (nothing else
            # would read then).
            if self._inbox or self.v.awaiting_ms is None or self.io.pending_output():
                self._pump(stop_on_release=True)
            while self.v.awaiting_ms is not None and not self.stopping:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break  # no answer: step holding the previous command
                self.io.wait(min(_POLL_S, left))
                self._pump(stop_on_release=True)
            if self.stopping:
                return
            v = self.v
            if (self.clock.hold_idle and v.estimate is not None
                    and not (v.armed and v.mode == MODE_GUIDED)):
                # Nothing moves before it is driven: once a sample is out (arming needs one),
                # keep the time and the sensor's random draws still, so the run does not
                # depend on how long the setup took.
                self.io.wait(_POLL_S)
                continue
            self._step(self.v.odometry_period_ms)

    def _status_line(self) -> None:
        if self.status is None:
            return
        now = time.monotonic()
        if now < self._next_status:
            return
        self._next_status = now + _STATUS_EVERY_S
        v, p = self.v, self.v.plant
        sp = "none" if v.last_setpoint is None else "w={:.3f} v={:.3f}".format(*v.last_setpoint)
        self.status.write(
            f"vfo-sim t={v.now_ms / 1000.0:.3f}s theta={p.theta:.3f} x={p.x:.3f} y={p.y:.3f}"
            f" mode={MODE_NAMES.get(v.mode, v.mode)} armed={int(v.armed)} last_sp=({sp})\n"
        )
        self.status.flush()
