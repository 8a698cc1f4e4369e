"""Parameter definitions and the validated in-memory store (pure, no I/O).

`PARAM_DEFS` is the single table; add a row to add a parameter. Relations between parameters
live in `CROSS_CHECKS` (functions of a candidate snapshot), so a set that would break one is
refused whichever side of the relation it changes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.vfo import ControllerConfig, Limits
from vfo_rt.mission.route import MAX_DIST_DEFAULT_M, RouteSettings

REAL32: int = mav.MAV_PARAM_TYPE_REAL32
INT32: int = mav.MAV_PARAM_TYPE_INT32
INT8: int = mav.MAV_PARAM_TYPE_INT8
_INT_LIMITS = {INT8: (-(2**7), 2**7 - 1), INT32: (-(2**31), 2**31 - 1)}
PARAM_ID_LEN = 16  # PARAM_VALUE.param_id is char[16]

Value = float | int


@dataclass(frozen=True, slots=True)
class ParamDef:
    name: str
    mav_type: int  # REAL32, INT32 or INT8
    default: Value
    min: Value
    max: Value
    units: str = ""
    description: str = ""
    restart_required: bool = False  # stored at once, used by the service at its next start

    @property
    def is_int(self) -> bool:
        return self.mav_type != REAL32


def _p(name: str, mav_type: int, default: Value, lo: Value, hi: Value, units: str,
       description: str, restart: bool = False) -> ParamDef:
    return ParamDef(name, mav_type, default, lo, hi, units, description, restart)


PARAM_DEFS: tuple[ParamDef, ...] = (
    _p("VFO_K1", REAL32, 10.0, 0.01, 200.0, "1/s", "VFO orientation gain k1"),
    _p("VFO_KP", REAL32, 5.0, 0.01, 100.0, "1/s", "VFO position gain kp"),
    _p("VFO_ETA", REAL32, 3.5, 0.0001, 100.0, "1/s", "VFO directing gain eta, must be < VFO_KP"),
    _p("WP_SPEED", REAL32, 0.4, 0.01, 10.0, "m/s", "Cruise speed U2"),
    _p(
        "WP_RADIUS",
        REAL32,
        0.1,
        0.001,
        10.0,
        "m",
        "Acceptance radius when a way-point's param2 is 0",
    ),
    _p("VFO_PROFILE", INT8, 1, 0, 1, "", "Speed profile: 0 paper, 1 deceleration-limited"),
    _p("VFO_ACCEL_DEC", REAL32, 0.5, 0.01, 20.0, "m/s/s", "Deceleration of the practical profile"),
    # 120 deg/s, ArduPilot Rover's ATC_STR_RAT_MAX default: a rate a skid-steer can follow.
    _p("VFO_WMAX", REAL32, 2.0944, 0.0, 50.0, "rad/s", "Yaw-rate limit, 0 = off"),
    _p("VFO_VMAX", REAL32, 2.0, 0.0, 20.0, "m/s", "Speed limit, 0 = off"),
    _p(
        "VFO_TRACK_W", REAL32, 0.0, 0.0, 10.0, "m", "Track width for the wheel-speed limit, 0 = off"
    ),
    _p("VFO_WHEEL_MAX", REAL32, 0.0, 0.0, 20.0, "m/s", "Max wheel rim speed, 0 = off"),
    _p("VFO_YAW_TOL", REAL32, 0.005, 0.0001, 0.5, "rad", "Final orientation tolerance"),
    _p("VFO_RATE_HZ", INT32, 50, 10, 500, "Hz", "Control loop rate", restart=True),
    _p("VFO_ODOM_TMO", REAL32, 0.1, 0.01, 5.0, "s", "Odometry timeout"),
    _p("FS_GCS_ENABLE", INT8, 0, 0, 1, "", "Ground station lost: 0 continue, 1 hold"),
    _p("FS_GCS_TIMEOUT", REAL32, 5.0, 1.0, 120.0, "s", "Ground station lost timeout"),
    _p("SYSID_THISMAV", INT32, 1, 1, 255, "", "MAVLink system id", restart=True),
    # Last, so the indices of the older parameters stay what ground stations cached.
    _p(
        "VFO_MAX_DIST",
        REAL32,
        MAX_DIST_DEFAULT_M,
        1.0,
        1.0e6,
        "m",
        "Farthest a way-point may be from home; missions beyond are refused",
    ),
    _p("VFO_LAG_TAU", REAL32, 0.05, 0.0, 2.0, "s",
       "Vehicle response lag: the law steers the pose predicted this far ahead; arrival "
       "speed and final-stage gains allow for it"),
    _p("VFO_SETTLE_T", REAL32, 0.5, 0.0, 10.0, "s",
       "Complete once at rest in tolerance this long, then hold the pose; 0 = paper final stage"),
    _p("VFO_SETTLE_V", REAL32, 0.02, 0.001, 1.0, "m/s", "At rest: mean speed below this"),
    _p("VFO_SETTLE_W", REAL32, 0.05, 0.001, 1.0, "rad/s", "At rest: mean turn rate below this"),
    _p("VFO_REVERSE", INT8, 0, 0, 1, "", "1: the law may back up inside a forward segment"),
    _p("FENCE_ENABLE", INT8, 1, 0, 1, "",
       "1: the service enforces its geofence (uploads checked, HOLD on breach); 0: stored only"),
    _p("VFO_CORRIDOR", REAL32, 0.0, 0.0, 100.0, "m",
       "Predicted path must stay this close to the straight segments (per-segment eta "
       "shaping), else the upload is refused; 0 = off"),
    _p("VFO_AUTO_ETA", INT8, 0, 0, 1, "",
       "1: choose eta per segment from predicted paths (shortest path in the corridor)"),
)

# The paper's setting (Tables 1-4): its profile and final stage, limits off, reversing allowed.
PAPER_PARAMS: dict[str, Value] = {"VFO_PROFILE": 0, "VFO_WMAX": 0.0, "VFO_VMAX": 0.0,
                                  "VFO_REVERSE": 1, "VFO_SETTLE_T": 0.0, "VFO_LAG_TAU": 0.0}



def controller_config(v: Mapping[str, Value]) -> ControllerConfig:
    """The controller's configuration from parameter values (a store's snapshot): the one
    mapping the service, `vfo-rt simulate` and the reports use."""
    return ControllerConfig(
        k1=float(v["VFO_K1"]),
        profile="paper" if int(v["VFO_PROFILE"]) == 0 else "decel",
        a_dec_mps2=float(v["VFO_ACCEL_DEC"]),
        yaw_tol_rad=float(v["VFO_YAW_TOL"]),
        limits=Limits(float(v["VFO_WMAX"]), float(v["VFO_VMAX"]), float(v["VFO_TRACK_W"]),
                      float(v["VFO_WHEEL_MAX"])),
        lag_tau_s=float(v["VFO_LAG_TAU"]),
        allow_reverse=int(v["VFO_REVERSE"]) == 1,
        settle_s=float(v["VFO_SETTLE_T"]),
        settle_speed_mps=float(v["VFO_SETTLE_V"]),
        settle_rate_radps=float(v["VFO_SETTLE_W"]),
    )


def route_settings(v: Mapping[str, Value]) -> RouteSettings:
    """The route settings (gains, speed, radius, range) from parameter values."""
    return RouteSettings(kp=float(v["VFO_KP"]), eta=float(v["VFO_ETA"]),
                         u2_mps=float(v["WP_SPEED"]), eps_m=float(v["WP_RADIUS"]),
                         max_dist_m=float(v["VFO_MAX_DIST"]))


CrossCheck = tuple[tuple[str, ...], Callable[[Mapping[str, Value]], str | None]]


def _eta_below_kp(v: Mapping[str, Value]) -> str | None:
    # The VFO convergence proof needs 0 < eta < kp (eta > 0 is the table's minimum).
    if v["VFO_ETA"] < v["VFO_KP"]:
        return None
    return f"VFO_ETA ({v['VFO_ETA']:g}) must be < VFO_KP ({v['VFO_KP']:g})"


# (names involved, check): the names tell which values to revert when `load` breaks the check.
CROSS_CHECKS: tuple[CrossCheck, ...] = ((("VFO_ETA", "VFO_KP"), _eta_below_kp),)

Listener = Callable[[str, Value], None]


def _f32(x: float) -> float:
    """Round to float32, as values travel in PARAM_SET/PARAM_VALUE (inf if beyond range)."""
    try:
        return float(struct.unpack("<f", struct.pack("<f", x))[0])
    except OverflowError:
        return math.copysign(math.inf, x)


class ParamStore:
    def __init__(
        self,
        defs: Sequence[ParamDef] = PARAM_DEFS,
        cross_checks: Sequence[CrossCheck] = CROSS_CHECKS,
    ) -> None:
        self._defs = {d.name: d for d in defs}
        if len(self._defs) != len(defs):
            raise ValueError("duplicate parameter name")
        self._order = [d.name for d in defs]
        self._cross = tuple(cross_checks)
        self._values: dict[str, Value] = {}
        for d in defs:
            ok, reason, value = self._coerce(d, d.default)
            if len(d.name) > PARAM_ID_LEN or not ok:
                raise ValueError(f"bad definition {d.name}: {reason or 'name too long'}")
            self._values[d.name] = value
        bad = self._cross_problems(self._values)
        if bad:
            raise ValueError(f"defaults break a cross-check: {bad[0][1]}")
        self._listeners: list[Listener] = []

    # ---- lookup ------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._defs

    def names(self) -> list[str]:
        """Names in index order (the param_index of PARAM_VALUE)."""
        return list(self._order)

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def index_of(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str | None:
        return self._order[index] if 0 <= index < len(self._order) else None

    def get(self, name: str) -> Value:
        return self._values[name]

    def snapshot(self) -> dict[str, Value]:
        return dict(self._values)

    # ---- change ------------------------------------------------------------------------

    def add_listener(self, callback: Listener) -> None:
        """callback(name, value) after each change (not for a set to the same value)."""
        self._listeners.append(callback)

    def check(self, name: str, value: object) -> tuple[bool, str]:
        """Would set(name, value) succeed? (ok, reason)."""
        d = self._defs.get(name)
        if d is None:
            return False, f"unknown parameter {name}"
        ok, reason, coerced = self._coerce(d, value)
        if not ok:
            return False, reason
        bad = self._cross_problems({**self._values, name: coerced})
        return (False, bad[0][1]) if bad else (True, "")

    def set(self, name: str, value: object) -> tuple[bool, str]:
        """Set after type, range and cross-checks; (ok, reason why not)."""
        ok, reason = self.check(name, value)
        if not ok:
            return False, reason
        _, _, coerced = self._coerce(self._defs[name], value)
        self._commit({name: coerced})
        return True, ""

    def load(self, data: Mapping[str, object]) -> list[str]:
        """Take the valid entries of `data` (e.g. persisted values), all at once so a saved
        kp/eta pair is checked together. Returns the problems; bad entries keep their value."""
        problems: list[str] = []
        candidate = dict(self._values)
        for name, value in data.items():
            d = self._defs.get(name)
            if d is None:
                problems.append(f"unknown parameter {name} ignored")
                continue
            ok, reason, coerced = self._coerce(d, value)
            if ok:
                candidate[name] = coerced
            else:
                problems.append(f"{name} ignored: {reason}")
        # Revert the names of broken checks to their current, consistent values until none
        # fails; this ends at worst with everything reverted, which passes.
        while bad := self._cross_problems(candidate):
            names, reason = bad[0]
            problems.append(f"{', '.join(names)} ignored: {reason}")
            for n in names:
                candidate[n] = self._values[n]
        self._commit({n: v for n, v in candidate.items() if v != self._values[n]})
        return problems

    # ---- internals ---------------------------------------------------------------------

    def _coerce(self, d: ParamDef, value: object) -> tuple[bool, str, Value]:
        # bool is an int subclass; a JSON true is not a parameter value.
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False, "not a number", 0
        x = float(value)
        if not math.isfinite(x):
            return False, "not finite", 0
        if d.is_int:
            if not x.is_integer():
                return False, "must be an integer", 0
            lo, hi = _INT_LIMITS[d.mav_type]
            v: Value = int(x)
            in_range = d.min <= v <= d.max and lo <= v <= hi
        else:
            v = x
            # Compare as float32: a GCS setting the exact minimum 0.01 sends float32(0.01),
            # which is a hair below the double 0.01.
            in_range = _f32(d.min) <= _f32(x) <= _f32(d.max)
        if not in_range:
            return False, f"{x:g} outside [{d.min:g}, {d.max:g}]", 0
        return True, "", v

    def _cross_problems(self, values: Mapping[str, Value]) -> list[tuple[tuple[str, ...], str]]:
        out = []
        for names, check in self._cross:
            if all(n in values for n in names) and (reason := check(values)) is not None:
                out.append((names, reason))
        return out

    def _commit(self, changes: Mapping[str, Value]) -> None:
        changed = [(n, v) for n, v in changes.items() if self._values[n] != v]
        self._values.update(changes)
        for name, value in changed:
            for cb in list(self._listeners):
                cb(name, value)
