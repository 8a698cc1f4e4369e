"""A scripted ground station: a pymavlink client on loopback, for tests, tools and the demo.

It heartbeats from every wait (so the service keeps knowing it), books STATUSTEXTs (long
ones joined from their chunks), reached items and the service's modes on the way, and every
wait is bounded: `recv`/`command`/`set_param`/`wait_text` give None on timeout, `expect*`,
`require`, `ensure_param` and `wait_heartbeat` raise GcsError saying what was missing.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.cli import mission_client
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mission.items import MissionItem
from vfo_rt.testing.harness import LO, Harness

SERVICE = (1, 1)  # the service's system / component id toward ground stations
Cond = Callable[[Any], bool]


IN_PROGRESS_WAIT_S = 10.0  # the final ACK of a command answered IN_PROGRESS

class GcsError(TimeoutError):
    """A bounded wait ended without the answer; the message says which."""


def accepted(ack: Any) -> bool:
    """A COMMAND_ACK (or None) that says MAV_RESULT_ACCEPTED."""
    return ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED


def param_id(m: Any) -> str:
    v = m.param_id
    if isinstance(v, bytes | bytearray):
        v = v.decode(errors="replace")
    return str(v).split("\x00", 1)[0]


class GroundStation:
    """target: `port` is the service's udpin ground-station port (or a whole URL).

    heartbeat_period_s None: never heartbeat. only_from: ignore messages from other ids.
    harness: every 0.5 s a wait checks its children are alive (a dead child ends the wait
    with HarnessError rather than a timeout). poll_s: recv granularity (timing precision).
    """

    def __init__(self, port: int | str, sysid: int = 255, compid: int = 190, *,
                 heartbeat_period_s: float | None = 0.5, only_from: tuple[int, int] | None = None,
                 harness: Harness | None = None, poll_s: float = 0.05,
                 command_timeout_s: float = 5.0, command_tries: int = 1,
                 param_timeout_s: float = 5.0, param_tries: int = 1) -> None:
        url = f"udpout:{LO}:{port}" if isinstance(port, int) else port
        self.conn = mission_client.connect(url, source_system=sysid, source_component=compid)
        self.sysid = sysid
        self.heartbeat_period_s = heartbeat_period_s
        self.only_from = only_from
        self.harness = harness
        self.poll_s = poll_s
        self.command_timeout_s, self.command_tries = command_timeout_s, command_tries
        self.param_timeout_s, self.param_tries = param_timeout_s, param_tries
        self.texts: list[tuple[float, str]] = []  # (arrival, STATUSTEXT)
        self.severities: list[tuple[int, str]] = []  # (severity, STATUSTEXT)
        self.in_progress = 0  # COMMAND_ACK IN_PROGRESS answers seen by command()
        self.reached: list[int] = []  # MISSION_ITEM_REACHED seqs
        self.modes: list[tuple[float, int, bool]] = []  # service heartbeats: t, mode, armed
        self.on_message: Callable[[Any], None] | None = None
        self.beating = heartbeat_period_s is not None
        self.last_beat = -math.inf
        self._next_check = 0.0
        self._chunks: dict[int, list[str]] = {}

    @property
    def statustexts(self) -> list[str]:
        return [t for _, t in self.texts]

    def close(self) -> None:
        self.conn.close()

    def beat(self) -> None:
        now = time.monotonic()
        if self.beating and self.heartbeat_period_s is not None \
                and now - self.last_beat >= self.heartbeat_period_s:
            self.last_beat = now
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mav.MAV_STATE_ACTIVE)

    def _book(self, m: Any) -> None:
        t, now = m.get_type(), time.monotonic()
        if t == "STATUSTEXT":
            text = str(m.text).split("\x00", 1)[0]
            self.severities.append((int(m.severity), text))
            cid = int(getattr(m, "id", 0) or 0)
            if cid:  # a chunk of a long text: join until the short (last) chunk
                parts = self._chunks.setdefault(cid, [])
                parts.append(text)
                if len(text) < 50 or len(parts) >= 8:
                    self.texts.append((now, "".join(self._chunks.pop(cid))))
            else:
                self.texts.append((now, text))
        elif t == "MISSION_ITEM_REACHED":
            self.reached.append(int(m.seq))
        elif t == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == SERVICE:
            armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            self.modes.append((now, int(m.custom_mode), armed))

    def recv(self, types: Sequence[str] | None = None, timeout: float = 5.0,
             cond: Cond | None = None) -> Any | None:
        """The next message of `types` (None: any) meeting `cond`, or None after timeout s."""
        deadline = time.monotonic() + timeout
        while (left := deadline - (now := time.monotonic())) > 0:
            self.beat()
            if self.harness is not None and now >= self._next_check:
                self._next_check = now + 0.5
                self.harness.check_alive()
            m = self.conn.recv_match(blocking=True, timeout=min(self.poll_s, left))
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if self.only_from and (m.get_srcSystem(), m.get_srcComponent()) != self.only_from:
                continue
            self._book(m)
            if self.on_message is not None:
                self.on_message(m)
            if (types is None or m.get_type() in types) and (cond is None or cond(m)):
                return m
        return None

    def expect(self, types: Sequence[str] | None, timeout: float, cond: Cond | None = None,
               what: str = "") -> Any:
        m = self.recv(types, timeout, cond)
        if m is None:
            raise GcsError(f"no {what or ', '.join(types or ['message'])} within {timeout:g} s")
        return m

    def idle(self, seconds: float) -> None:
        """Listen (and keep beating) for `seconds`."""
        self.recv(["__none__"], seconds)

    def wait_heartbeat(self, timeout: float = 15.0) -> Any:
        """The service's heartbeat (raises GcsError); from then on commands target it."""
        m = self.expect(["HEARTBEAT"], timeout,
                        lambda m: (m.get_srcSystem(), m.get_srcComponent()) == SERVICE,
                        "heartbeat from the service")
        self.conn.target_system, self.conn.target_component = SERVICE
        return m

    wait_service = wait_heartbeat

    # --- commands ----------------------------------------------------------------------------
    def command(self, cmd: int, *params: float, timeout: float | None = None,
                tries: int | None = None) -> Any | None:
        """COMMAND_LONG, resent up to `tries` times; its final COMMAND_ACK or None. After an
        IN_PROGRESS (arming waits for the autopilot) it is not resent: the final ACK is awaited
        for up to IN_PROGRESS_WAIT_S, as MAVSDK and QGroundControl do."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for _ in range(tries or self.command_tries):
            self.conn.mav.command_long_send(*SERVICE, cmd, 0, *p)
            ack = self.recv(["COMMAND_ACK"], timeout or self.command_timeout_s,
                            lambda m: m.command == cmd)
            if ack is not None and ack.result == mav.MAV_RESULT_IN_PROGRESS:
                self.in_progress += 1
                ack = self.recv(["COMMAND_ACK"], IN_PROGRESS_WAIT_S,
                                lambda m: m.command == cmd
                                and m.result != mav.MAV_RESULT_IN_PROGRESS)
            if ack is not None:
                return ack
        return None

    def require(self, cmd: int, *params: float, timeout: float | None = None) -> Any:
        """command() that raises GcsError unless it is accepted (last STATUSTEXT as reason)."""
        ack = self.command(cmd, *params, timeout=timeout)
        if not accepted(ack):
            why = "no COMMAND_ACK" if ack is None else f"result {ack.result}"
            last = self.texts[-1][1] if self.texts else "no reason given"
            raise GcsError(f"command {cmd} refused ({why}): {last}")
        return ack

    def arm(self, arm: bool = True) -> Any | None:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def set_mode(self, mode: int) -> Any | None:
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    # --- parameters --------------------------------------------------------------------------
    def set_param(self, name: str, value: float, ptype: int = mav.MAV_PARAM_TYPE_REAL32,
                  tries: int | None = None, timeout: float | None = None) -> Any | None:
        """PARAM_SET, resent up to `tries` times; the PARAM_VALUE answer or None."""
        for _ in range(tries or self.param_tries):
            self.conn.mav.param_set_send(*SERVICE, name.encode(), value, ptype)
            m = self.recv(["PARAM_VALUE"], timeout or self.param_timeout_s,
                          lambda m: param_id(m) == name)
            if m is not None:
                return m
        return None

    def ensure_param(self, name: str, value: float, ptype: int = mav.MAV_PARAM_TYPE_REAL32,
                     tries: int = 3, timeout: float | None = None) -> Any:
        """set_param() that raises GcsError without an answer or when the value did not take."""
        m = self.set_param(name, value, ptype, tries, timeout)
        if m is None:
            raise GcsError(f"no PARAM_VALUE for {name} after {tries} tries")
        if abs(m.param_value - value) > 1e-6:
            raise GcsError(f"{name} refused: still {m.param_value:g}")
        return m

    def ensure_params(self, values: Mapping[str, float]) -> None:
        """ensure_param() for each value that is not the service's default already."""
        defaults = ParamStore().snapshot()
        for name, v in values.items():
            if v != defaults[name]:
                self.ensure_param(name, v)

    def get_param(self, name: str, tries: int | None = None,
                  timeout: float | None = None) -> Any | None:
        for _ in range(tries or self.param_tries):
            self.conn.mav.param_request_read_send(*SERVICE, name.encode(), -1)
            m = self.recv(["PARAM_VALUE"], timeout or self.param_timeout_s,
                          lambda m: param_id(m) == name)
            if m is not None:
                return m
        return None

    read_param = get_param

    def position(self, timeout: float = 3.0) -> Any | None:
        return self.recv(["LOCAL_POSITION_NED"], timeout)

    def upload(self, items: Sequence[MissionItem], **kw: Any) -> None:
        """The mission through vfo_rt.cli.mission_client (raises MissionTransferError),
        heartbeating on every item."""
        kw.setdefault("progress", lambda _i, _n: self.beat())
        mission_client.upload(self.conn, list(items), target_system=SERVICE[0],
                              target_component=SERVICE[1], **kw)

    # --- STATUSTEXT --------------------------------------------------------------------------
    def text_seen(self, pattern: str, since: float = -math.inf) -> tuple[float, re.Match[str]] | None:
        """The first booked text at or after `since` matching `pattern`: (arrival, match)."""
        rx = re.compile(pattern)
        for t, text in self.texts:
            if t >= since and (m := rx.search(text)):
                return t, m
        return None

    def wait_text(self, pattern: str, timeout: float,
                  since: float = -math.inf) -> re.Match[str] | None:
        """A STATUSTEXT (booked already, or within timeout s) matching `pattern`, or None."""
        hit = self.wait_text_at(pattern, timeout, since)
        return None if hit is None else hit[1]

    def wait_text_at(self, pattern: str, timeout: float,
                     since: float = -math.inf) -> tuple[float, re.Match[str]] | None:
        deadline = time.monotonic() + timeout
        while (hit := self.text_seen(pattern, since)) is None:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.recv(["STATUSTEXT"], left)
        return hit

    def expect_text(self, pattern: str, timeout: float,
                    since: float = -math.inf) -> tuple[float, re.Match[str]]:
        """wait_text_at() that raises GcsError listing the texts seen."""
        hit = self.wait_text_at(pattern, timeout, since)
        if hit is None:
            raise GcsError(f"no STATUSTEXT matching {pattern!r} within {timeout:g} s; "
                           f"seen: {self.statustexts[-10:]}")
        return hit
