"""A longer hostile-input campaign against the service's receive path.

    python -m tools.fuzz [--seconds 60] [--atheris] [--structured]

Feeds the same in-memory Service the tests use. With --atheris (pip install atheris) the
inputs are coverage-guided; without it they come from a seeded generator of random bytes,
mutated valid frames and valid messages with hostile fields. It stops at the first escaped
exception or changed mission/parameters and prints the input that did it.

--structured turns each input into well-formed frames (valid CRC) of the messages a ground
station sends, their fields drawn from the input's bytes with a bias to the values that
matter (our system id, the parameter names, NaN, limits), including whole mission uploads
with hostile items. Such input may legitimately change state, so the check is on invariants
instead: no escaped exception, every parameter finite and within its range, and the route
being flown always the stored mission (a refused or partial upload leaves both as they were).
"""

from __future__ import annotations

import argparse
import functools
import math
import random
import struct
import sys
import time
from typing import Any

from vfo_rt.io.clock import SimClock
from vfo_rt.io.memlink import MemoryLink, encoder, hostile_inputs
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import to_mission_item_int
from vfo_rt.service.service import Service, ServiceConfig


def make_service():
    from pymavlink.dialects.v20 import ardupilotmega as mav

    clock = SimClock(100.0)
    veh, gcs = MemoryLink(1, 191), MemoryLink(1, 1)
    svc = Service(ServiceConfig(), veh, [gcs], clock=clock, wall=clock)
    enc = encoder(255, 190)
    items = read_mission_file(builtin_mission("simA"))
    gcs.inbox.append(bytes(mav.MAVLink_mission_count_message(1, 1, len(items), 0).pack(enc)))
    svc.read_links(clock.now())
    for it in items:
        gcs.inbox.append(bytes(to_mission_item_int(it, 1, 1).pack(enc)))
        svc.read_links(clock.now())
    gcs.sent.clear()
    return svc, gcs, clock


def one_input(state, data: bytes) -> None:
    svc, gcs, clock = state
    mission, params = svc.missions.mission, svc.params.snapshot()
    gcs.inbox.append(data)
    clock.advance(0.02)
    svc.tick(clock.now(), clock.now())
    gcs.sent.clear()
    if svc.counters.exceptions or svc.missions.validator_errors:
        raise AssertionError(f"an exception escaped a handler on input {data!r}")
    if svc.missions.mission != mission or svc.params.snapshot() != params or svc.armed:
        raise AssertionError(f"state changed by hostile input {data!r}")


# --- structured inputs ------------------------------------------------------------------------
@functools.cache
def _gcs_messages() -> list[Any]:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    return [mav.MAVLink_heartbeat_message, mav.MAVLink_param_request_list_message,
            mav.MAVLink_param_request_read_message, mav.MAVLink_param_set_message,
            mav.MAVLink_mission_request_list_message, mav.MAVLink_mission_count_message,
            mav.MAVLink_mission_item_int_message, mav.MAVLink_mission_item_message,
            mav.MAVLink_mission_request_int_message, mav.MAVLink_mission_request_message,
            mav.MAVLink_mission_ack_message, mav.MAVLink_mission_clear_all_message,
            mav.MAVLink_mission_set_current_message, mav.MAVLink_command_long_message,
            mav.MAVLink_command_int_message, mav.MAVLink_set_mode_message,
            mav.MAVLink_request_data_stream_message, mav.MAVLink_file_transfer_protocol_message,
            mav.MAVLink_timesync_message, mav.MAVLink_set_position_target_local_ned_message,
            mav.MAVLink_manual_control_message, mav.MAVLink_statustext_message]


_INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535),
               "int16_t": (-32768, 32767), "uint32_t": (0, 2**32 - 1),
               "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
               "int64_t": (-2**63, 2**63 - 1)}
_FLOATS = (0.0, 1.0, -1.0, 0.5, 2.0, 5.0, 50.0, 1e-3, 1e38, -1e38, math.nan, math.inf,
           -math.inf, 21196.0)
_COMMANDS = (400, 176, 300, 224, 512, 511, 520, 410, 183, 178, 194, 246, 0, 65535)


class _Bytes:
    """Reads choices from an input's bytes; past the end everything is 0 (a short input is
    still a valid, if dull, sequence of messages)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.i = data, 0

    def left(self) -> int:
        return len(self.data) - self.i

    def take(self, n: int) -> bytes:
        b = self.data[self.i:self.i + n]
        self.i += n
        return b + bytes(n - len(b))

    def u8(self) -> int:
        return self.take(1)[0]

    def pick(self, seq: Any) -> Any:
        return seq[self.u8() % len(seq)]


def _field(r: _Bytes, name: str, ftype: str, n: int, names: list[bytes]) -> Any:
    if name == "target_system":
        return r.pick((1, 1, 1, 1, 0, 255, 2))
    if name == "target_component":
        return r.pick((1, 1, 1, 0, 191, 190))
    if name == "command":
        return r.pick(_COMMANDS) if r.u8() < 224 else struct.unpack("<H", r.take(2))[0]
    if ftype == "char":
        k = r.u8()
        raw = names[k % len(names)] if k < 200 else r.take(n)
        return raw[:n]
    if ftype in ("float", "double"):
        k = r.u8()
        if k < 160:
            return _FLOATS[k % len(_FLOATS)]
        return struct.unpack("<f", r.take(4))[0]
    lo, hi = _INT_RANGES[ftype]
    k = r.u8()
    if k < 128:
        v = k % 8  # small values: seq numbers, frames, modes, flags
    elif k < 160:
        v = hi if k & 1 else lo
    else:
        v = int.from_bytes(r.take((hi.bit_length() + 7) // 8), "little", signed=lo < 0)
    return max(lo, min(hi, v))


def _message(r: _Bytes, cls: Any, names: list[bytes]) -> Any:
    args = []
    for name, ftype, n in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths):
        if n and ftype != "char":
            args.append([_field(r, name, ftype, 0, names) for _ in range(n)])
        else:
            args.append(_field(r, name, ftype, n or 1, names))
    return cls(*args)


def structured_frames(data: bytes, enc: Any, names: list[bytes]) -> list[bytes]:
    """Up to 8 well-formed frames from an input: single messages, or a whole mission upload
    (MISSION_COUNT then its items in order, each item's fields hostile)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    r = _Bytes(data)
    msgs: list[Any] = []
    classes = _gcs_messages()
    while r.left() > 0 and len(msgs) < 8:
        op = r.u8()
        if op < 32:  # an upload
            n = 1 + op % 6
            msgs.append(mav.MAVLink_mission_count_message(1, 1, n, 0))
            for seq in range(n):
                m = _message(r, mav.MAVLink_mission_item_int_message, names)
                m.seq, m.target_system, m.target_component, m.mission_type = seq, 1, 1, 0
                msgs.append(m)
        else:
            msgs.append(_message(r, classes[op % len(classes)], names))
    out = []
    for m in msgs:
        try:
            out.append(bytes(m.pack(enc, force_mavlink1=m.id < 256 and r.u8() < 16)))
        except (struct.error, OverflowError, ValueError, TypeError):
            continue  # a value pymavlink cannot encode never reaches the wire either
    return out


def invariants(svc: Any) -> str | None:
    """What must hold whatever a station sent; None when it does."""
    if svc.counters.exceptions:
        return "an exception escaped a handler"
    if svc.missions.validator_errors:
        return "the mission validator raised something other than a refusal"
    for name, value in svc.params.snapshot().items():
        d = svc.params.definition(name)
        if not (math.isfinite(value) and d.min <= value <= d.max):
            return f"parameter {name} = {value} outside [{d.min}, {d.max}]"
    if svc.route is not None and tuple(svc.route.items) != tuple(svc.missions.mission):
        return "the route flown is not the stored mission"
    if svc.route is not None and svc.route.plan is not None:
        plan = svc.route.plan
        if not all(math.isfinite(t) for t in plan.theta_rad):
            return "a planned orientation is not finite"
        if not all(math.isfinite(w.x_m) and math.isfinite(w.y_m) for w in plan.waypoints):
            return "a planned way-point is not finite"
    return None


def structured_input(state: Any, data: bytes) -> None:
    svc, gcs, clock, enc, names = state
    for frame in structured_frames(data, enc, names):
        gcs.inbox.append(frame)
        svc.read_links(clock.now())
    clock.advance(0.02)
    svc.tick(clock.now(), clock.now())
    gcs.sent.clear()
    if (why := invariants(svc)) is not None:
        raise AssertionError(f"{why}, after input {data!r}")


def structured_state() -> Any:
    from vfo_rt.io.memlink import encoder

    svc, gcs, clock = make_service()
    names = [n.encode() for n in svc.params.names()] + [b"", b"NOPE", b"VFO_KP\x00x"]
    return svc, gcs, clock, encoder(255, 190), names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.fuzz", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--atheris", action="store_true", help="coverage-guided (needs atheris)")
    ap.add_argument("--structured", action="store_true",
                    help="well-formed frames with hostile fields; checks invariants")
    args, rest = ap.parse_known_args(argv)
    state = structured_state() if args.structured else make_service()
    run = structured_input if args.structured else one_input
    if args.atheris:
        try:
            import atheris
        except ImportError:
            print("atheris is not installed: pip install atheris", file=sys.stderr)
            return 2
        atheris.instrument_all()  # coverage of the Python code loaded so far (all of vfo_rt)
        atheris.Setup([sys.argv[0], f"-max_total_time={int(args.seconds)}", *rest],
                      lambda data: run(state, data))
        atheris.Fuzz()
        return 0
    rnd = random.Random(args.seed)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < args.seconds:
        batch = ([rnd.randbytes(rnd.randint(1, 200)) for _ in range(1000)] if args.structured
                 else hostile_inputs(rnd, 1000))
        for data in batch:
            run(state, data)
        n += 1000
    dt = time.monotonic() - t0
    held = "invariants held" if args.structured else "state unchanged"
    print(f"{n} inputs in {dt:.1f} s ({n / dt:.0f}/s): no escaped exception, {held}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
