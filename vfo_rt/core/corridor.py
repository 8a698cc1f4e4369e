"""Corridor shaping and gain choice: per-segment eta from predicted paths.

Why eta: VFO's path between way-points i-1 and i bows away from the straight segment by about
(eta_i / kp) x its length (h = kp e - eta ||e|| g(theta_ti) points off e by that angle), so the
deviation is nearly proportional to eta_i: on the 24-mission set, eta 3.5 -> 2.7 m worst,
0.5 -> 0.36 m, 0.25 -> 0.19 m (kp 5). A smaller eta turns more on the spot at the corners,
which is no slower at the speeds the yaw-rate limit allows. So:

- `choose_etas` (VFO_AUTO_ETA): predicts the mission with eta scaled by each of CANDIDATES on
  every segment, takes for each segment the candidate with the shortest path on that segment,
  predicts that combination too, and keeps the shortest admissible run (complete, every
  way-point passed, inside the corridor when one is set); within LENGTH_TIE of the shortest,
  the fastest.
- `keep_corridor` (VFO_CORRIDOR > 0): while a segment's predicted path leaves TARGET x the
  corridor, scales that segment's eta down by the ratio (the deviation is about linear in it),
  down to ETA_MIN_FRACTION x kp, and predicts again; stops inside, or raises CorridorError with
  the worst deviation and where. TARGET leaves a margin for what the plant model does not know.

The plan keeps its way-points: only eta (and with it the planned orientations S0-S7) changes,
so every way-point is still passed within its epsilon, at its planned orientation.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from vfo_rt.core.planner import Plan
from vfo_rt.core.planner import plan as make_plan
from vfo_rt.core.plant import Plant
from vfo_rt.core.prediction import Prediction, SegmentStats, predict_segments
from vfo_rt.core.vfo import ControllerConfig

CANDIDATES = (1.0, 0.5, 0.25, 0.12)  # x VFO_ETA, tried by choose_etas
LENGTH_TIE = 0.005  # paths within 0.5 % of the shortest count as equal: the fastest wins
TARGET = 0.85  # shape to this fraction of the corridor (margin for the plant model)
ETA_MIN_FRACTION = 0.005  # eta never below this x kp
MAX_ROUNDS = 8  # predictions keep_corridor may make


class CorridorError(ValueError):
    """The corridor cannot be kept: the best prediction still leaves it."""

    def __init__(self, corridor_m: float, prediction: Prediction) -> None:
        self.corridor_m = corridor_m
        self.prediction = prediction
        super().__init__(f"corridor {corridor_m:g} m cannot be kept: predicted "
                         f"{prediction.max_dev_m:.2f} m off")

    @property
    def unchecked(self) -> bool:
        """The prediction did not reach the end (too long, or no convergence)."""
        return not (self.prediction.complete and self.prediction.all_within_eps)


@dataclass(frozen=True)
class Shaped:
    plan: Plan
    prediction: Prediction
    predictions_run: int  # how many predictions it took (the cost)


def with_etas(plan: Plan, etas: list[float] | tuple[float, ...] | None) -> Plan:
    """`plan` re-planned (orientations S0-S7) with per-segment etas (None: its global eta)."""
    return make_plan(plan.waypoints, plan.theta_rad[-1], plan.kp, plan.eta, plan.start_xy,
                     etas=None if etas is None else tuple(etas))


class _Predictor:
    def __init__(self, config: ControllerConfig, start_pose: tuple[float, float, float],
                 rate_hz: float, plant: Plant | None, segment: int = 1) -> None:
        self.config, self.start, self.rate, self.plant = config, start_pose, rate_hz, plant
        self.segment = segment
        self.runs = 0

    def __call__(self, plan: Plan) -> tuple[Prediction, SegmentStats]:
        self.runs += 1
        plant = None
        if self.plant is not None:  # a given plant is copied: every run starts from rest
            plant = copy.deepcopy(self.plant)
        return predict_segments(plan, self.config, self.start, self.rate, plant,
                                segment=self.segment)


def _admissible(p: Prediction, corridor_m: float) -> bool:
    inside = corridor_m <= 0.0 or p.max_dev_m <= corridor_m
    return p.complete and p.all_within_eps and inside


def _better(a: Prediction, b: Prediction) -> bool:
    """Is a better than b: shorter, or as short (LENGTH_TIE) and faster."""
    if a.path_length_m < b.path_length_m * (1.0 - LENGTH_TIE):
        return True
    if b.path_length_m < a.path_length_m * (1.0 - LENGTH_TIE):
        return False
    return a.duration_s < b.duration_s


def choose_etas(plan: Plan, run: _Predictor, corridor_m: float
                ) -> tuple[Plan, Prediction, SegmentStats]:
    cands: list[tuple[Plan, Prediction, SegmentStats]] = []
    n = plan.n
    for f in CANDIDATES:
        p = with_etas(plan, [plan.eta * f] * n) if f != 1.0 else plan
        cands.append((p, *run(p)))
    # Per segment, the candidate with the shortest path while that segment was active.
    best_f = [min(range(len(CANDIDATES)), key=lambda c: cands[c][2].length_m[i])
              for i in range(n)]
    if len(set(best_f)) > 1:
        mixed = with_etas(plan, [plan.eta * CANDIDATES[c] for c in best_f])
        cands.append((mixed, *run(mixed)))
    # Inside TARGET x corridor: no corridor rounds are needed after the choice.
    ok = [c for c in cands if _admissible(c[1], TARGET * corridor_m)] or \
         [c for c in cands if _admissible(c[1], corridor_m)] or \
         [c for c in cands if c[1].complete and c[1].all_within_eps] or cands
    best = ok[0]
    for c in ok[1:]:
        if _better(c[1], best[1]):
            best = c
    return best


def keep_corridor(plan: Plan, pred: Prediction, stats: SegmentStats, run: _Predictor,
                  corridor_m: float) -> tuple[Plan, Prediction]:
    """Scale down the eta of the segments that leave TARGET x corridor until inside."""
    target = TARGET * corridor_m
    eta_min = ETA_MIN_FRACTION * plan.kp
    best_plan, best = plan, pred
    etas = [plan.eta_of(i) for i in range(1, plan.n + 1)]
    rounds = 0
    while pred.max_dev_m > target and rounds < MAX_ROUNDS:
        rounds += 1
        changed = False
        for i, d in enumerate(stats.max_dev_m):
            if d > target and etas[i] > eta_min:
                etas[i] = max(eta_min, etas[i] * 0.95 * target / d)
                changed = True
        if not changed:
            break
        plan = with_etas(plan, etas)
        pred, stats = run(plan)
        if pred.complete and pred.all_within_eps and pred.max_dev_m < best.max_dev_m:
            best_plan, best = plan, pred
    if best.max_dev_m > corridor_m or not (best.complete and best.all_within_eps):
        raise CorridorError(corridor_m, best)
    return best_plan, best


def shape(
    plan: Plan,
    config: ControllerConfig,
    start_pose: tuple[float, float, float],
    rate_hz: float,
    corridor_m: float = 0.0,
    auto_eta: bool = False,
    plant: Plant | None = None,
    segment: int = 1,
) -> Shaped:
    """The plan to drive and its prediction: eta chosen (auto_eta) and shaped to keep the
    corridor (corridor_m > 0). Both off: the plan as it is, predicted. Raises CorridorError."""
    run = _Predictor(config, start_pose, rate_hz, plant, segment)
    if auto_eta:
        plan, pred, stats = choose_etas(plan, run, corridor_m)
    else:
        pred, stats = run(plan)
    if corridor_m > 0.0:
        if not (pred.complete and pred.all_within_eps):
            raise CorridorError(corridor_m, pred)  # cannot be checked: refused, not guessed
        plan, pred = keep_corridor(plan, pred, stats, run, corridor_m)
    return Shaped(plan, pred, run.runs)
