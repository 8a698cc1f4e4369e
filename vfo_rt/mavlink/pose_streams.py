"""Pose stream negotiation with the firmware, sans-IO: what to ask, what it granted, what came.

One SET_MESSAGE_INTERVAL per stream; its COMMAND_ACK decides what happens next:

| answer | next step |
|---|---|
| ACCEPTED | done; the rate is then measured from the samples themselves |
| DENIED, ArduPilot "too fast" | ask SCHED_LOOP_RATE (PARAM_REQUEST_READ) once, then the fastest interval its scheduler accepts: interval_ms x 800 >= 1e6 / SCHED_LOOP_RATE, i.e. 25 ms (40 Hz) at 50 |
| DENIED without a loop rate / again | twice the interval, at most `MAX_FALLBACKS` times, then the firmware's default |
| UNSUPPORTED, FAILED, "No ap_message for mavlink id (N)" | that stream is not available (ODOMETRY: LPN + ATTITUDE instead) |
| no answer in `ACK_TIMEOUT_S` | resent after 1, 2, 4 s (`MAX_TRIES`), then the firmware's default |

COMMAND_ACK names only the command, not the stream, so answers are matched in the order the
requests went out (the firmware answers commands on a link in order). A lost ACK can shift that
matching by one; the measured rate still says what the firmware does.

Once every stream is settled the received sample rate is measured over `MEASURE_S` (firmware
clock and wall clock: a SITL at --speedup K gives K times the samples per wall second) and
announced in `texts`, with what to change on the autopilot to get more.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

ACK_TIMEOUT_S = 1.0
MAX_TRIES = 3  # sends of one interval without an answer
MAX_FALLBACKS = 3  # slower intervals tried after DENIED
PARAM_TIMEOUT_S = 1.0
PARAM_TRIES = 2
MEASURE_S = 2.0  # wall time of samples behind an announced rate
MEASURE_MIN_SAMPLES = 10
LOOP_RATE_PARAM = "SCHED_LOOP_RATE"

# Request states.
SEND, WAIT, NEED_LOOP, OK, GONE = "send", "wait", "need_loop", "ok", "gone"
POSE_IDS = (mav.MAVLINK_MSG_ID_ODOMETRY, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mav.MAVLINK_MSG_ID_ATTITUDE)


def ardupilot_min_interval_us(loop_rate_hz: float) -> int:
    """The fastest interval ArduPilot's cap_message_interval accepts: it truncates the request
    to whole ms and refuses interval_ms * 800 < loop period in us."""
    period_us = int(1e6 / loop_rate_hz)
    return math.ceil(period_us / 800) * 1000


def loop_rate_for_interval(interval_us: float) -> int:
    """The SCHED_LOOP_RATE at which ArduPilot accepts `interval_us`."""
    return math.ceil(1e6 / (int(interval_us // 1000) * 800))


@dataclass(slots=True)
class Request:
    msg_id: int
    want_us: float  # what the service asked for (0: the firmware's default)
    cur_us: float  # what is being asked now (after fallbacks)
    state: str = SEND
    tries: int = 0
    fallbacks: int = 0
    next_s: float = 0.0
    result: int | None = None  # last COMMAND_ACK result
    too_fast: bool = False  # denied for speed (ArduPilot says "too fast")


@dataclass(slots=True)
class Rates:
    boot_hz: float  # samples per second of firmware time
    wall_hz: float  # samples per wall second
    speedup: float  # firmware seconds per wall second


class StreamNegotiator:
    def __init__(self, fw_sysid: int, fw_compid: int) -> None:
        self.fw_sysid, self.fw_compid = fw_sysid, fw_compid
        self.reqs: dict[int, Request] = {}
        self._fifo: list[tuple[int, float]] = []  # (msg_id, sent wall s) awaiting a COMMAND_ACK
        self.rate_hz = 0.0
        self.loop_rate_hz: float | None = None
        self._param_tries = 0
        self._param_next_s: float | None = None  # None: not asked for
        self._window: deque[tuple[float, int]] = deque()  # (wall s, firmware ms) of recent samples
        self._rates: Rates | None = None  # the last full window's (see rates)
        self.announced = False
        self._measuring = False  # the window holds only samples from after settling
        self.texts: list[str] = []  # for the operator (the service relays them)
        self.commands_sent = 0

    # ---- control ---------------------------------------------------------------------
    def start(self, rate_hz: float, now_s: float, streams: dict[int, float],
              ask_loop_rate: bool) -> list[Any]:
        """A new negotiation: `streams` maps message id -> wanted interval (us)."""
        self.rate_hz = rate_hz
        self.reqs = {i: Request(i, us, us, next_s=now_s) for i, us in streams.items()}
        self._fifo.clear()
        self._window.clear()
        self._rates, self.announced, self._measuring = None, False, False
        out = self.poll(now_s)
        if ask_loop_rate and self.loop_rate_hz is None and self._param_tries == 0:
            out += self._ask_loop_rate(now_s)
            self._param_next_s = None  # asked ahead; asked again only if a DENIED needs it
        return out

    def defaults(self, msg_ids: tuple[int, ...], now_s: float) -> list[Any]:
        """Put streams back to the firmware's default interval (0), answers tracked likewise."""
        for i in msg_ids:
            self.reqs[i] = Request(i, 0.0, 0.0, next_s=now_s)
        self._measuring = False
        return self.poll(now_s)

    def shift(self, dt_s: float) -> None:
        """Move every pending time by dt_s: requests made before the caller knew the time were
        stamped 0 (the service asks for streams the moment its link comes up)."""
        self._fifo = [(i, t + dt_s) for i, t in self._fifo]
        for r in self.reqs.values():
            r.next_s += dt_s
        if self._param_next_s is not None:
            self._param_next_s += dt_s

    @property
    def settled(self) -> bool:
        return bool(self.reqs) and all(r.state in (OK, GONE) for r in self.reqs.values())

    def state(self, msg_id: int) -> str | None:
        r = self.reqs.get(msg_id)
        return r.state if r else None

    # ---- input -----------------------------------------------------------------------
    def on_ack(self, result: int, now_s: float) -> None:
        self._expire(now_s)
        if not self._fifo:
            return  # not ours (or late after a timeout)
        msg_id, _ = self._fifo.pop(0)
        r = self.reqs.get(msg_id)
        if r is None or r.state != WAIT:
            return
        r.result = result
        if result == mav.MAV_RESULT_ACCEPTED or r.want_us == 0:
            r.state = OK
        elif result == mav.MAV_RESULT_DENIED and r.fallbacks < MAX_FALLBACKS:
            self._fall_back(r, now_s)
        else:  # UNSUPPORTED, FAILED, or denied again and again: the firmware's default
            r.state = GONE

    def on_text(self, text: str) -> None:
        """ArduPilot explains its DENIED answers in a STATUSTEXT."""
        if text.startswith("No ap_message for mavlink id ("):
            digits = text[len("No ap_message for mavlink id ("):].rstrip(")")
            if digits.isdigit() and int(digits) in self.reqs:
                self.reqs[int(digits)].state = GONE
        elif text.startswith("Requested rate for message ID "):
            words = text.split()
            if len(words) > 5 and words[5].isdigit() and int(words[5]) in self.reqs:
                self.reqs[int(words[5])].too_fast = True

    def on_param(self, name: str, value: float, now_s: float) -> None:
        if name != LOOP_RATE_PARAM or not (math.isfinite(value) and value > 0):
            return
        self.loop_rate_hz = value
        self._param_next_s = None
        for r in self.reqs.values():
            if r.state == NEED_LOOP:
                self._fall_back(r, now_s)

    @property
    def rates(self) -> Rates | None:
        """The sample rate over the last MEASURE_S of samples; after the window is cleared
        (streams granted, a reboot) the last full window's until the new one is full. Worked
        out when asked (a few times a second at most), not at every sample."""
        self._measure()
        return self._rates

    def _measure(self) -> bool:
        """Rates from the window into _rates when it holds enough; True if it did."""
        w = self._window
        n = len(w) - 1
        if n < MEASURE_MIN_SAMPLES:
            return False
        dw, db = w[-1][0] - w[0][0], (w[-1][1] - w[0][1]) * 1e-3
        if dw < MEASURE_S or db <= 0:
            return False
        self._rates = Rates(n / db, n / dw, db / dw)
        return True

    def on_sample(self, wall_s: float, t_ms: int) -> None:
        w = self._window
        if not self._measuring and self.settled:  # the flag first: settled walks every stream
            self._measuring = True
            self._measure()  # what the window held stands until the new one is full
            w.clear()  # samples from before the grant would lower the rate measured
        if w and t_ms <= w[-1][1]:
            self._measure()
            w.clear()  # a new time base (reboot): measure afresh
        w.append((wall_s, t_ms))
        while len(w) > MEASURE_MIN_SAMPLES + 1 and w[-1][0] - w[1][0] >= MEASURE_S:
            w.popleft()  # keep just over MEASURE_S of samples
        # the window's span first: until it holds MEASURE_S there is nothing to announce, and
        # a lockstep flight (0.1 ms of wall time a sample) may never get there
        if (not self.announced and w[-1][0] - w[0][0] >= MEASURE_S and self.settled
                and self._measure()):
            self.announced = True
            self.texts += self.report()

    # ---- output ----------------------------------------------------------------------
    def poll(self, now_s: float) -> list[Any]:
        """Requests due now: first sends, fallbacks, resends after no answer."""
        self._expire(now_s)
        out: list[Any] = []
        for r in self.reqs.values():
            if r.state == SEND and now_s >= r.next_s:
                r.state, r.tries = WAIT, r.tries + 1
                r.next_s = now_s + ACK_TIMEOUT_S * 2 ** (r.tries - 1)  # 1, 2, 4 s
                self._fifo.append((r.msg_id, now_s))
                out.append(self._command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, r.msg_id, r.cur_us))
            elif r.state == NEED_LOOP and self._param_next_s is None:
                self._fall_back(r, now_s, doubling=True)  # no loop rate to be had
        if self._param_next_s is not None and now_s >= self._param_next_s:
            out += self._ask_loop_rate(now_s)
        return out

    def report(self) -> list[str]:
        """What the operator needs: the rate in use and how to get more (short lines: each
        goes out in one STATUSTEXT behind a prefix)."""
        rates = self.rates
        if rates is None:
            return []
        odo = self.reqs.get(mav.MAVLINK_MSG_ID_ODOMETRY)
        via = "ODOMETRY" if odo is not None and odo.state == OK else "LPN+ATTITUDE"
        out = [f"Pose {rates.boot_hz:.0f} Hz via {via} (want {self.rate_hz:.0f})"]
        if rates.boot_hz >= 0.9 * self.rate_hz:
            return out
        pose = [r for r in self.reqs.values() if r.msg_id in POSE_IDS and r.want_us > 0]
        if any(r.too_fast or r.fallbacks for r in pose) and self.rate_hz > 0:
            need = loop_rate_for_interval(1e6 / self.rate_hz)
            now = f" (now {self.loop_rate_hz:.0f})" if self.loop_rate_hz else ""
            out.append(f"More: SCHED_LOOP_RATE>={need}{now}, reboot")
        else:
            out.append("More: raise SRn_POSITION, SRn_EXTRA1, baud")
        return out

    # ---- internals -------------------------------------------------------------------
    def _fall_back(self, r: Request, now_s: float, doubling: bool = False) -> None:
        r.fallbacks += 1
        r.tries = 0
        r.state, r.next_s = SEND, now_s
        if not doubling and self.loop_rate_hz is not None:
            floor_us = ardupilot_min_interval_us(self.loop_rate_hz)
            if floor_us > r.cur_us:
                r.cur_us = float(floor_us)
                return
        if not doubling and self.loop_rate_hz is None and self._param_tries < PARAM_TRIES:
            r.state = NEED_LOOP  # poll() asks for SCHED_LOOP_RATE, on_param() resumes
            if self._param_next_s is None:
                self._param_next_s = now_s
            return
        r.cur_us *= 2.0

    def _ask_loop_rate(self, now_s: float) -> list[Any]:
        if self._param_tries >= PARAM_TRIES:
            self._param_next_s = None  # no answer: NEED_LOOP requests fall back by doubling
            return []
        self._param_tries += 1
        self._param_next_s = now_s + PARAM_TIMEOUT_S
        self.commands_sent += 1
        return [mav.MAVLink_param_request_read_message(
            self.fw_sysid, self.fw_compid, LOOP_RATE_PARAM.encode(), -1)]

    def _expire(self, now_s: float) -> None:
        """Requests whose answer did not come in time: resend (bounded), then give up."""
        while self._fifo and now_s - self._fifo[0][1] >= ACK_TIMEOUT_S:
            msg_id, _ = self._fifo.pop(0)
            r = self.reqs.get(msg_id)
            if r is not None and r.state == WAIT:
                r.state = SEND if r.tries < MAX_TRIES else GONE

    def _command(self, cmd: int, p1: float, p2: float) -> Any:
        self.commands_sent += 1
        return mav.MAVLink_command_long_message(
            self.fw_sysid, self.fw_compid, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
