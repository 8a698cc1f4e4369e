"""The discrete-time VFO way-point follower: eqs. (20)-(31), switching (26), final stage.

One `step()` per control period with the measured pose; the command is held until the next
step (zero-order hold). Pure maths: no I/O, no clock; the caller passes the sample time.

Conventions: pose (theta_rad, x_m, y_m) with theta as measured, wrapped to (-pi, pi]. The
controller unwraps it internally so that theta and the auxiliary orientation theta_a evolve
continuously, exactly as the continuous-time law does; the final orientation error is taken
on the nearest branch, so the vehicle never makes a full turn in place at the end.

Import the controller from `vfo_rt.core.vfo`: it picks the mypyc-compiled copy of this file
when that is current, else this one.

Why one file of ~440 lines: setup.py compiles exactly this module with mypyc, and the step's
whole hot path (law, switching, final stage, limits) must stay inside it to run compiled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import atan2, cos, hypot, isfinite, sin, sqrt

from vfo_rt.core.arrival import Settle, arrival_speed, lag_pd_gains, lookahead_m
from vfo_rt.core.planner import Plan, VfoInputError, check_gains

PI = math.pi
TWO_PI = 2.0 * math.pi
PROFILE_PAPER = "paper"  # rho of (45)
PROFILE_DECEL = "decel"  # u2 = arrival_speed(U2, a_dec, lag, ||e_N||) cos(alpha), last segment
PROFILES = (PROFILE_PAPER, PROFILE_DECEL)

# Which limit scaled the last command (Status.limit).
LIMIT_NONE, LIMIT_YAW_RATE, LIMIT_SPEED, LIMIT_WHEEL = 0, 1, 2, 3
LIMIT_NAMES = ("none", "yaw_rate", "speed", "wheel")


@dataclass(frozen=True, slots=True)
class Limits:
    """Actuator limits; 0 switches a limit off. All off reproduces the paper."""

    omega_max_radps: float = 0.0
    v_max_mps: float = 0.0
    track_width_m: float = 0.0  # differential drive: wheel speeds are v +- omega * W / 2
    wheel_speed_max_mps: float = 0.0

    def __post_init__(self) -> None:
        for name in ("omega_max_radps", "v_max_mps", "track_width_m", "wheel_speed_max_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise VfoInputError(None, f"{name} must be >= 0 (0 = off)", f"{v}")

    @property
    def wheel_active(self) -> bool:
        return self.track_width_m > 0.0 and self.wheel_speed_max_mps > 0.0


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    k1: float = 10.0  # orientation gain, 1/s
    profile: str = PROFILE_PAPER
    a_dec_mps2: float = 0.5  # deceleration of the decel profile
    yaw_tol_rad: float = 1e-3  # final orientation error that completes the mission
    limits: Limits = Limits()
    lag_tau_s: float = 0.0  # the plant's response lag (decel profile and final-stage gains)
    allow_reverse: bool = True  # False: u2 never opposes the segment's direction sgnU2_i
    # Final stage. settle_s = 0: the paper's (u2 = 0, complete at the first sample with the
    # yaw in tolerance). settle_s > 0: regulate to the pose, complete once at rest in
    # tolerance for settle_s (mean speed/turn rate below the thresholds), and keep holding.
    settle_s: float = 0.0
    settle_speed_mps: float = 0.02
    settle_rate_radps: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.k1) and self.k1 > 0.0):
            raise VfoInputError(None, "k1 must be > 0", f"k1={self.k1}")
        if self.profile not in PROFILES:
            raise VfoInputError(None, f"profile must be one of {PROFILES}", self.profile)
        if not (math.isfinite(self.a_dec_mps2) and self.a_dec_mps2 > 0.0):
            raise VfoInputError(None, "a_dec must be > 0", f"{self.a_dec_mps2}")
        if not (math.isfinite(self.yaw_tol_rad) and self.yaw_tol_rad > 0.0):
            raise VfoInputError(None, "yaw tolerance must be > 0", f"{self.yaw_tol_rad}")
        for name in ("lag_tau_s", "settle_s", "settle_speed_mps", "settle_rate_radps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise VfoInputError(None, f"{name} must be >= 0", f"{v}")


class Status:
    """What the last step saw and did. Updated in place each step (no allocation in the loop);
    copy the fields you want to keep. alpha and the cross-track distance are computed on read."""

    __slots__ = (
        "t_s", "segment", "theta_a_rad", "e_norm_m", "u1_radps", "u2_mps", "limit",
        "final_stage", "complete", "passed", "_c", "_s", "_h2", "_h3", "_x", "_y",
        "_ax", "_ay", "_bx", "_by",
    )  # fmt: skip

    def __init__(self) -> None:
        self.t_s = 0.0
        self.segment = 1  # active segment i (1..N)
        self.theta_a_rad = 0.0
        self.e_norm_m = 0.0
        self.u1_radps = 0.0
        self.u2_mps = 0.0
        self.limit = LIMIT_NONE
        self.final_stage = False  # inside eps_N: turning to theta_tN
        self.complete = False
        # (way-point index i, mission seq, time since mission start in s), in order passed
        self.passed: list[tuple[int, int, float]] = []
        self._c = self._s = self._h2 = self._h3 = 0.0
        self._x = self._y = self._ax = self._ay = self._bx = self._by = 0.0

    @property
    def alpha_rad(self) -> float:
        """Angle from the heading g2(theta) to h_i (cos(alpha) scales u2)."""
        c, s, h2, h3 = self._c, self._s, self._h2, self._h3
        return math.atan2(c * h3 - s * h2, c * h2 + s * h3)

    @property
    def xtrack_m(self) -> float:
        """Signed distance from the straight segment (way-point i-1 -> i), + to its right."""
        dx, dy = self._bx - self._ax, self._by - self._ay
        d = math.hypot(dx, dy)
        if d == 0.0:
            return 0.0
        # NED: x north, y east, so "right of the direction of travel" is + for this cross product
        return ((self._y - self._ay) * dx - (self._x - self._ax) * dy) / d


class VfoController:
    """Drives a unicycle through a Plan. Call step() at a fixed period."""

    def __init__(self, plan: Plan, config: ControllerConfig | None = None) -> None:
        cfg = config or ControllerConfig()
        check_gains(plan.kp, plan.eta, cfg.k1)
        self.status = Status()
        self._apply_config(cfg)
        self._load_plan(plan)
        self.reset()

    def set_config(self, config: ControllerConfig) -> None:
        """New gains/profile/limits, effective from the next step (mission state is kept)."""
        check_gains(self.plan.kp, self.plan.eta, config.k1)
        self._apply_config(config)

    def _apply_config(self, cfg: ControllerConfig) -> None:
        self.config = cfg
        self._k1 = cfg.k1
        self._decel = cfg.profile == PROFILE_DECEL
        self._a_dec = cfg.a_dec_mps2
        self._yaw_tol = cfg.yaw_tol_rad
        self._lag = cfg.lag_tau_s
        self._rev = cfg.allow_reverse
        self._settle = (Settle(cfg.settle_s, cfg.settle_speed_mps, cfg.settle_rate_radps)
                        if cfg.settle_s > 0.0 else None)
        self._k1_final, self._c_final = lag_pd_gains(cfg.k1, cfg.lag_tau_s)
        lim = cfg.limits
        # The limits as plain floats for the per-step check (0 = off).
        self._wmax = lim.omega_max_radps
        self._vmax = lim.v_max_mps
        self._wheel_max = lim.wheel_speed_max_mps if lim.wheel_active else 0.0
        self._half_track = 0.5 * lim.track_width_m

    # -- mission state -----------------------------------------------------------------------
    def _load_plan(self, plan: Plan) -> None:
        self.plan = plan
        self._n = plan.n
        self._kp = plan.kp
        # Per-segment tuples, index i-1: target, eta_i*sgn, sgn, eps, U2, cos/sin of theta_ti,
        # "is the last segment", mission seq. step() unpacks the current one (self._cur).
        n = plan.n
        self._seg = [
            (w.x_m, w.y_m, plan.eta_of(i) * float(w.sgn), float(w.sgn), w.eps_m, w.u2_mps,
             math.cos(th), math.sin(th), i == n, w.seq)
            for i, (w, th) in enumerate(zip(plan.waypoints, plan.theta_rad, strict=True), start=1)
        ]
        self._theta_final = plan.theta_rad[-1]

    def reset(self, segment: int = 1) -> None:
        """Start (or restart) the mission at `segment`; the next step is time zero."""
        if not 1 <= segment <= self._n:
            raise VfoInputError(segment, f"segment must be in 1..{self._n}")
        self.status = Status()
        self.status.segment = segment
        self._t0: float | None = None
        self._th_meas: float | None = None  # last measured (wrapped) yaw
        self._th = 0.0  # unwrapped yaw
        self._tha: float | None = None  # continuous theta_a
        self._px = self._py = math.nan  # last position (for the pass-through test)
        self._rho_n: float | None = None  # rho_N of (45), fixed when segment N starts
        # The lagged response to the commands (first order, VFO_LAG_TAU): the rates the rover
        # has now, which the final stage allows for. Model-based, so free of sensor noise.
        self._t_model: float | None = None
        self._w_est = self._v_est = 0.0
        if self._settle is not None:
            self._settle.reset()
        self._go_to(segment, None)

    def replace_plan(self, plan: Plan, segment: int) -> None:
        """Swap the plan while driving: continue toward `segment` of the new plan, keeping time."""
        check_gains(plan.kp, plan.eta, self._k1)
        passed = self.status.passed
        t0, th_meas, th, tha = self._t0, self._th_meas, self._th, self._tha
        self._load_plan(plan)
        self.reset(segment)
        self.status.passed = passed
        self._t0, self._th_meas, self._th, self._tha = t0, th_meas, th, tha

    def set_segment(self, segment: int) -> None:
        """Jump to `segment` (MAV_CMD_DO_SET_MISSION_CURRENT) from wherever the vehicle is."""
        if not 1 <= segment <= self._n:
            raise VfoInputError(segment, f"segment must be in 1..{self._n}")
        self._rho_n = None
        if self._settle is not None:
            self._settle.reset()
        self._go_to(segment, None)
        st = self.status
        st.segment, st.final_stage, st.complete = segment, False, False

    def resync(self) -> None:
        """After a gap in odometry: the vehicle may have turned by more than pi and moved
        since the last sample, so neither the yaw unwrapping nor the pass-through test may
        bridge the gap. The next step takes its yaw on the branch nearest theta_a."""
        self._th_meas = None
        self._px = self._py = math.nan

    def _go_to(self, segment: int, start_xy: tuple[float, float] | None) -> None:
        """Make `segment` the active one; start_xy is where it starts (None: the next pose)."""
        self._i = segment
        self._cur = self._seg[segment - 1]
        self._seg_start = start_xy
        self._seg_changed = True  # Status's segment end points are refreshed by the next step

    # -- the control law ---------------------------------------------------------------------
    def step(self, t_s: float, theta_rad: float, x_m: float, y_m: float) -> tuple[float, float]:
        """One control period: measured pose in, held command (u1 rad/s, u2 m/s) out."""
        st = self.status
        # One isfinite() on the sum settles the usual case: it is finite only if all three are.
        if not isfinite(theta_rad + x_m + y_m) and not (
            isfinite(theta_rad) and isfinite(x_m) and isfinite(y_m)
        ):
            # A bad sample is not a reason to move: stop until a good one arrives.
            st.u1_radps = st.u2_mps = 0.0
            return 0.0, 0.0
        if self._t0 is None:
            self._t0 = t_s
        st.t_s = t_s
        # Unwrap the measured yaw: successive samples differ by less than pi.
        th_meas = self._th_meas
        if th_meas is None:  # first sample (or after resync): the branch nearest theta_a
            tha0 = self._tha
            th = theta_rad if tha0 is None else theta_rad + TWO_PI * round((tha0 - theta_rad) / TWO_PI)
        else:
            d = theta_rad - th_meas
            if d > PI:
                d -= TWO_PI
            elif d < -PI:
                d += TWO_PI
            th = self._th + d
        self._th_meas = theta_rad
        self._th = th
        if self._seg_start is None:
            self._seg_start = (x_m, y_m)
        if self._lag > 0.0:
            tm = self._t_model
            if tm is not None and t_s > tm:
                a = -math.expm1((tm - t_s) / self._lag)
                self._w_est += (st.u1_radps - self._w_est) * a
                self._v_est += (st.u2_mps - self._v_est) * a
            self._t_model = t_s

        if st.final_stage:
            return self._final(t_s, theta_rad, x_m, y_m)

        xt, yt, ks, sgn, eps, u2c, gtx, gty, last, _seq = self._cur
        ex = xt - x_m
        ey = yt - y_m
        ne = hypot(ex, ey)
        # Switching (26). Also counts a way-point whose eps-disc was crossed between samples;
        # the cheap reject of _crossed() is inlined (NaN before the first sample compares False).
        dx = x_m - self._px
        dy = y_m - self._py
        dd = dx * dx + dy * dy
        if ne <= eps or (dd > 0.0 and ne <= eps + sqrt(dd)
                         and self._crossed(xt, yt, eps, ne, x_m, y_m)):
            if not self._pass(t_s, x_m, y_m, ne):
                return self._final(t_s, theta_rad, x_m, y_m)
            xt, yt, ks, sgn, eps, u2c, gtx, gty, last, _seq = self._cur
            ex = xt - x_m
            ey = yt - y_m
            ne = hypot(ex, ey)
        self._px = x_m
        self._py = y_m
        ne_meas = ne
        thl = th
        lag = self._lag
        if lag > 0.0:
            # The law on the pose the lagging rover will have in tau (the switching above
            # stays on the measured one): it turns and slows in time for the corners.
            off = lookahead_m(self._v_est, lag, ne)
            thl = th + lag * self._w_est
            exl = ex - off * cos(th)
            eyl = ey - off * sin(th)
            nel = hypot(exl, eyl)
            if nel > 0.0:
                ex, ey, ne = exl, eyl, nel

        kp = self._kp
        k = ks * ne  # eta sgn ||e||
        h2 = kp * ex - k * gtx  # (20)-(21)
        h3 = kp * ey - k * gty
        nh2 = h2 * h2 + h3 * h3
        nh = sqrt(nh2)
        a = atan2(sgn * h3, sgn * h2)  # (22), made continuous below
        tha = self._tha
        if tha is None:
            tha = th
        tha = a + TWO_PI * round((tha - a) / TWO_PI)
        self._tha = tha

        c = cos(thl)
        s = sin(thl)
        gh = c * h2 + s * h3  # g2(theta)^T h = ||h|| cos(alpha)
        if not last:
            u2 = u2c * gh / nh  # (34)
        elif self._decel:
            u2 = arrival_speed(u2c, self._a_dec, self._lag, ne) * gh / nh
        else:
            if self._rho_n is None:
                self._rho_n = u2c / nh  # (45): rho_N = U2 / ||h_N(tau_(N-1))||
            u2 = self._rho_n * gh
        if not self._rev and sgn * u2 < 0.0:
            u2 = 0.0  # turn on the spot rather than back up inside a forward segment
        # (29)-(31): theta_a' from h' with q*' = g2(theta) u2 and e' = -q*'.
        qdx = c * u2
        qdy = s * u2
        vd = k * (ex * qdx + ey * qdy) / (ne * ne)  # -eta sgn (e^T e'/||e||) with e' = -q*'
        h2d = vd * gtx - kp * qdx
        h3d = vd * gty - kp * qdy
        thad = (h3d * h2 - h2d * h3) / nh2
        u1 = self._k1 * (tha - thl) + thad  # (28)

        st.theta_a_rad = tha
        st.e_norm_m = ne_meas
        st._c = c
        st._s = s
        st._h2 = h2
        st._h3 = h3
        st._x = x_m
        st._y = y_m
        if self._seg_changed:
            self._seg_changed = False
            st._ax, st._ay = self._seg_start
            st._bx = xt
            st._by = yt
        return self._limit(u1, u2)

    def _pass(self, t_s: float, x: float, y: float, ne: float) -> bool:
        """The active way-point was reached: record it and make the next one active, as many
        as this move reached. False when it was way-point N (the final stage begins)."""
        st = self.status
        i = self._i
        while True:
            xt, yt, _ks, _sgn, eps, *_, seq = self._cur
            st.passed.append((i, seq, t_s - self._t0))  # type: ignore[operator]
            if i >= self._n:
                st.final_stage = True
                st.e_norm_m = ne
                self._px, self._py = x, y
                return False
            i += 1
            st.segment = i
            self._go_to(i, (xt, yt))
            xt, yt, _ks, _sgn, eps, *_ = self._cur
            ne = hypot(xt - x, yt - y)
            if not (ne <= eps or self._crossed(xt, yt, eps, ne, x, y)):
                return True

    def _crossed(self, xt: float, yt: float, eps: float, ne: float, x: float, y: float) -> bool:
        """Did the straight move from the last sample to this one pass within eps of the target?"""
        px, py = self._px, self._py
        dx, dy = x - px, y - py
        dd = dx * dx + dy * dy
        # Cheap reject first; NaN (no previous sample) compares False.
        if not dd > 0.0 or ne > eps + math.sqrt(dd):
            return False
        t = ((xt - px) * dx + (yt - py) * dy) / dd
        if not 0.0 < t < 1.0:
            return False
        return math.hypot(px + t * dx - xt, py + t * dy - yt) <= eps

    def _final(self, t_s: float, theta_meas: float, x_m: float, y_m: float) -> tuple[float, float]:
        """Inside eps_N. Paper (settle_s = 0): u2 = 0, u1 = k1 (theta_tN - theta) on the nearest
        branch. Otherwise regulate to the pose: u1 as above and u2 proportional to the position
        error along the heading (gains the lagged plant follows), until settled, and after."""
        st = self.status
        err = self._theta_final - theta_meas
        err -= TWO_PI * round(err / TWO_PI)
        st.theta_a_rad = self._th + err
        settle = self._settle
        if settle is None:
            if abs(err) <= self._yaw_tol:
                st.complete = True
            return self._limit(self._k1 * err, 0.0)
        xt, yt, _ks, _sgn, eps, u2c, *_ = self._cur
        ex = xt - x_m
        ey = yt - y_m
        ne = hypot(ex, ey)
        st.e_norm_m = ne
        along = cos(self._th) * ex + sin(self._th) * ey
        # Regulate where the lagging rover will be, not where it is: still moving at v_est and
        # turning at w_est, it goes on by about tau times those.
        kv, cv = lag_pd_gains(self._kp, self._lag)
        u2 = kv * (along - cv * self._v_est)
        u2 = max(-u2c, min(u2c, u2))
        if settle.update(t_s, self._th, x_m, y_m, ne, err, eps, self._yaw_tol):
            st.complete = True
        return self._limit(self._k1_final * (err - self._c_final * self._w_est), u2)

    def _limit(self, u1: float, u2: float) -> tuple[float, float]:
        """Scale (u1, u2) by one common factor so every limit holds and the curvature is kept."""
        u1, u2, which = scale_to_limits(u1, u2, self._wmax, self._vmax, self._half_track,
                                        self._wheel_max)
        st = self.status
        st.limit = which
        st.u1_radps = u1
        st.u2_mps = u2
        return u1, u2


def scale_to_limits(u1: float, u2: float, wmax: float, vmax: float, half_track: float,
                    wheel_max: float) -> tuple[float, float, int]:
    """(u1, u2) divided by the one factor that brings |u1| <= wmax, |u2| <= vmax and the
    wheel speeds |u2| + half_track |u1| <= wheel_max (0 = that limit off); and which limit
    set the factor (LIMIT_*). One common factor keeps the curvature u1/u2, so the path."""
    scale = 1.0
    which = LIMIT_NONE
    if wmax > 0.0:
        r = abs(u1) / wmax
        if r > scale:
            scale, which = r, LIMIT_YAW_RATE
    if vmax > 0.0:
        r = abs(u2) / vmax
        if r > scale:
            scale, which = r, LIMIT_SPEED
    if wheel_max > 0.0:
        r = (abs(u2) + half_track * abs(u1)) / wheel_max
        if r > scale:
            scale, which = r, LIMIT_WHEEL
    if which:
        return u1 / scale, u2 / scale, which
    return u1, u2, which

