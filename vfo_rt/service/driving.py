"""The service's driving state as an explicit state machine (pure: no sockets, no clocks).

The state has five orthogonal regions, each one enum; `TABLE` maps (region state, event) to a
`Step`: the region's next state and the name of the action the service must take, or a
refusal (the text the operator is told). An event goes to every region: if any region refuses
it, nothing changes and the first refusal (in `REGIONS` order) is the answer; otherwise each
region that has a row for it moves, and a region without a row ignores the event.

- `Phase`: where the mission is (none, not started, under way, complete) and whether AUTO
  drives it. "Under way" means the controller has been stepped since its last reset, so AUTO
  after HOLD resumes instead of starting over; the `*_STALE` phases are under way with a
  firmware that restarted since, whose time base the controller state no longer fits, so the
  next AUTO starts again at the current item.
- `Engagement`: whether the operator armed the vehicle and the autopilot did what that asks:
  ARMING (asked, the autopilot has not confirmed armed + GUIDED yet), ARMED (it has),
  OVERRIDDEN (armed, but a pilot or failsafe took the autopilot out of GUIDED).
- `Odometry`: whether the firmware's samples stopped coming (the odometry failsafe).
- `Stop`: which non-AUTO mode the operator chose (HOLD or GUIDED: both stand still).
- `Geofence`: whether the measured pose breaks the fence (the fence job): a breach stops
  AUTO (HOLD), and AUTO / MISSION_START are refused until the pose is inside again.

The mode reported to ground stations, `driving` and the rest are read from these states.

Only ARMED reports armed and drives; the mode reported is never AUTO while the engagement is
ARMING or OVERRIDDEN (the autopilot is not armed in GUIDED then). Extending: new states are new
enum members and new rows; nothing else in this module changes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from vfo_rt.mavlink import modes


class _Member(Enum):
    """Hashed by identity (a member is its own singleton and compares by identity anyway):
    Enum's own __hash__ is a Python call, paid per region in every table lookup, i.e. per
    control tick in handle(STEPPED)."""

    __hash__ = object.__hash__


class Phase(_Member):
    NO_MISSION = "no mission"
    READY = "ready"  # a mission, not started (controller reset)
    PAUSED = "paused"  # under way, not in AUTO
    STALE = "paused, firmware restarted since"
    DONE = "complete"
    DONE_STALE = "complete, firmware restarted since"
    AUTO_READY = "AUTO, not started"  # started by the first controller step
    AUTO_LIVE = "AUTO, under way"
    AUTO_STALE = "AUTO, under way, firmware restarted since"


class Engagement(_Member):
    DISARMED = "disarmed"
    ARMING = "arming"  # asked the autopilot for armed + GUIDED; no answer yet
    ARMED = "armed"
    OVERRIDDEN = "armed, autopilot out of GUIDED"


class Odometry(_Member):
    OK = "odometry ok"
    LOST = "odometry lost"


class Stop(_Member):
    HOLD = "HOLD"
    GUIDED = "GUIDED"


class Geofence(_Member):
    INSIDE = "inside the fence"  # or no fence, or FENCE_ENABLE 0
    BREACHED = "fence breached"


State = Phase | Engagement | Odometry | Stop | Geofence
REGIONS: tuple[type[Enum], ...] = (Phase, Engagement, Odometry, Stop, Geofence)


class Event(_Member):
    ARM = "arm"
    DISARM = "disarm"  # by the operator
    DROP_ARM = "drop arm"  # the firmware disarmed, refused to engage, or restarted (if armed)
    SET_AUTO = "set AUTO"
    SET_HOLD = "set HOLD"
    SET_GUIDED = "set GUIDED"
    STOP = "stop"  # a failsafe or the firmware leaving GUIDED: AUTO -> HOLD, said aloud
    MISSION_START = "mission start"
    SET_CURRENT = "set current item"
    NEW_MISSION = "new mission"  # a mission installed from its start (not carried over)
    CLEAR = "clear mission"
    STEPPED = "controller stepped"
    COMPLETED = "mission complete"
    FW_RESTARTED = "firmware restarted"
    ODOM_LOST = "odometry lost"
    ODOM_BACK = "odometry back"
    FW_ENGAGED = "autopilot armed in GUIDED"
    FW_REFUSED = "autopilot refused arming/GUIDED"  # or never confirmed it
    FW_LEFT_GUIDED = "autopilot left GUIDED"  # a pilot's switch or its own failsafe
    FENCE_BREACH = "fence breached"  # the measured pose left the fence
    FENCE_BACK = "fence no longer breached"  # inside again, the fence changed or disabled


@dataclass(frozen=True, slots=True)
class Step:
    to: State | None = None  # None: the state stays (an action, or a refusal)
    action: str | None = None
    refuse: str | None = None  # the answer to an event this state does not take


# Actions (what the service does; see Service._act):
# start_current: restart the controller at the current item, announce "mission started"
# start_at: restart at the item the command names; restart: restart at way-point 1
# resume: announce resuming (after any accepted SET_AUTO the service also asks the firmware
#   for GUIDED again if it left GUIDED by itself)
# hold: leave AUTO (said aloud for STOP); reset_to / jump_to: make an item current with the
#   controller reset / keeping its time (under way); complete: mission-complete report
# request_arm: ask the autopilot for armed + GUIDED (the station's ACK waits: IN_PROGRESS);
#   engaged / arm_refused: the final answer; reengage: GUIDED again after an override
# overridden: say the autopilot left GUIDED; disarm: disengage the firmware
# odom_lost / odom_back: the failsafe
# fence_breach / fence_back: say the breach (CRITICAL, the zone and place named) / its end
P, E, OD, S, G, V = Phase, Engagement, Odometry, Stop, Geofence, Event
_HOLD = Step(P.READY, "hold")
TABLE: dict[tuple[State, Event], Step] = {
    # ---- Phase: no mission
    (P.NO_MISSION, V.SET_AUTO): Step(refuse="AUTO: no mission"),
    (P.NO_MISSION, V.MISSION_START): Step(refuse="Mission start: no mission"),
    (P.NO_MISSION, V.SET_CURRENT): Step(refuse="Set current: no mission"),
    (P.NO_MISSION, V.NEW_MISSION): Step(P.READY),
    (P.NO_MISSION, V.CLEAR): Step(P.NO_MISSION),
    # ---- Phase: a mission, not started
    (P.READY, V.SET_AUTO): Step(P.AUTO_READY, "start_current"),
    (P.READY, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.READY, V.SET_CURRENT): Step(P.READY, "reset_to"),
    (P.READY, V.NEW_MISSION): Step(P.READY),
    (P.READY, V.CLEAR): Step(P.NO_MISSION),
    # ---- Phase: under way, stopped
    (P.PAUSED, V.SET_AUTO): Step(P.AUTO_LIVE, "resume"),
    (P.PAUSED, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.PAUSED, V.SET_CURRENT): Step(P.PAUSED, "jump_to"),
    (P.PAUSED, V.CLEAR): Step(P.NO_MISSION),
    (P.PAUSED, V.FW_RESTARTED): Step(P.STALE),
    (P.STALE, V.SET_AUTO): Step(P.AUTO_READY, "start_current"),
    (P.STALE, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.STALE, V.SET_CURRENT): Step(P.STALE, "jump_to"),
    (P.STALE, V.CLEAR): Step(P.NO_MISSION),
    # ---- Phase: complete
    (P.DONE, V.SET_AUTO): Step(P.AUTO_READY, "restart"),
    (P.DONE, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.DONE, V.SET_CURRENT): Step(P.PAUSED, "jump_to"),
    (P.DONE, V.NEW_MISSION): Step(P.READY),
    (P.DONE, V.CLEAR): Step(P.NO_MISSION),
    (P.DONE, V.FW_RESTARTED): Step(P.DONE_STALE),
    (P.DONE_STALE, V.SET_AUTO): Step(P.AUTO_READY, "restart"),
    (P.DONE_STALE, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.DONE_STALE, V.SET_CURRENT): Step(P.STALE, "jump_to"),
    (P.DONE_STALE, V.NEW_MISSION): Step(P.READY),
    (P.DONE_STALE, V.CLEAR): Step(P.NO_MISSION),
    # ---- Phase: AUTO, not started (driving waits for arming and odometry)
    (P.AUTO_READY, V.SET_AUTO): Step(),  # already in AUTO
    (P.AUTO_READY, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.AUTO_READY, V.SET_CURRENT): Step(P.AUTO_READY, "reset_to"),
    (P.AUTO_READY, V.NEW_MISSION): Step(P.AUTO_READY),
    (P.AUTO_READY, V.STEPPED): Step(P.AUTO_LIVE),
    (P.AUTO_READY, V.SET_HOLD): _HOLD,
    (P.AUTO_READY, V.SET_GUIDED): _HOLD,
    (P.AUTO_READY, V.STOP): _HOLD,
    (P.AUTO_READY, V.DISARM): _HOLD,
    (P.AUTO_READY, V.DROP_ARM): _HOLD,
    (P.AUTO_READY, V.FW_LEFT_GUIDED): _HOLD,
    (P.AUTO_READY, V.FENCE_BREACH): _HOLD,
    (P.AUTO_READY, V.CLEAR): Step(P.NO_MISSION, "hold"),
    # ---- Phase: AUTO, under way
    (P.AUTO_LIVE, V.SET_AUTO): Step(),  # already in AUTO
    (P.AUTO_LIVE, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.AUTO_LIVE, V.SET_CURRENT): Step(P.AUTO_LIVE, "jump_to"),
    (P.AUTO_LIVE, V.COMPLETED): Step(P.DONE, "complete"),
    (P.AUTO_LIVE, V.FW_RESTARTED): Step(P.AUTO_STALE),
    (P.AUTO_LIVE, V.SET_HOLD): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.SET_GUIDED): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.STOP): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.DISARM): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.DROP_ARM): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.FW_LEFT_GUIDED): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.FENCE_BREACH): Step(P.PAUSED, "hold"),
    (P.AUTO_LIVE, V.CLEAR): Step(P.NO_MISSION, "hold"),
    (P.AUTO_STALE, V.SET_AUTO): Step(),  # already in AUTO
    (P.AUTO_STALE, V.MISSION_START): Step(P.AUTO_READY, "start_at"),
    (P.AUTO_STALE, V.SET_CURRENT): Step(P.AUTO_STALE, "jump_to"),
    (P.AUTO_STALE, V.COMPLETED): Step(P.DONE_STALE, "complete"),
    (P.AUTO_STALE, V.SET_HOLD): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.SET_GUIDED): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.STOP): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.DISARM): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.DROP_ARM): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.FW_LEFT_GUIDED): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.FENCE_BREACH): Step(P.STALE, "hold"),
    (P.AUTO_STALE, V.CLEAR): Step(P.NO_MISSION, "hold"),
    # ---- Engagement
    (E.DISARMED, V.ARM): Step(E.ARMING, "request_arm"),
    (E.DISARMED, V.DISARM): Step(action="disarm"),  # a firmware a previous run left armed
    (E.DISARMED, V.MISSION_START): Step(refuse="Mission start: not armed"),
    (E.DISARMED, V.DROP_ARM): Step(refuse="not armed"),  # nothing to drop: no stop either
    (E.ARMED, V.ARM): Step(),  # already armed
    (E.ARMED, V.DISARM): Step(E.DISARMED, "disarm"),
    (E.ARMED, V.DROP_ARM): Step(E.DISARMED, "disarm"),
    (E.ARMED, V.FW_LEFT_GUIDED): Step(E.OVERRIDDEN, "overridden"),
    (E.ARMED, V.FW_REFUSED): Step(E.DISARMED, "disarm"),  # armed on a belief it then broke
    (E.ARMING, V.ARM): Step(),  # still waiting for the autopilot
    (E.ARMING, V.FW_ENGAGED): Step(E.ARMED, "engaged"),
    (E.ARMING, V.FW_REFUSED): Step(E.DISARMED, "arm_refused"),
    (E.ARMING, V.DISARM): Step(E.DISARMED, "disarm"),
    (E.ARMING, V.DROP_ARM): Step(E.DISARMED, "disarm"),
    (E.OVERRIDDEN, V.ARM): Step(E.ARMING, "reengage"),
    (E.OVERRIDDEN, V.SET_AUTO): Step(E.ARMING, "reengage"),
    (E.OVERRIDDEN, V.MISSION_START): Step(E.ARMING, "reengage"),
    (E.OVERRIDDEN, V.DISARM): Step(E.DISARMED, "disarm"),
    (E.OVERRIDDEN, V.DROP_ARM): Step(E.DISARMED),  # the pilot disarmed it: command nothing
    # ---- Odometry
    (OD.OK, V.ODOM_LOST): Step(OD.LOST, "odom_lost"),
    (OD.LOST, V.ODOM_BACK): Step(OD.OK, "odom_back"),
    # ---- Stop mode (leaving AUTO by anything but the operator's GUIDED shows HOLD)
    (S.HOLD, V.SET_GUIDED): Step(S.GUIDED),
    (S.GUIDED, V.SET_HOLD): Step(S.HOLD),
    (S.GUIDED, V.SET_AUTO): Step(S.HOLD),
    (S.GUIDED, V.MISSION_START): Step(S.HOLD),
    # ---- Geofence
    (G.INSIDE, V.FENCE_BREACH): Step(G.BREACHED, "fence_breach"),
    (G.BREACHED, V.FENCE_BACK): Step(G.INSIDE, "fence_back"),
    (G.BREACHED, V.SET_AUTO): Step(refuse="AUTO: fence breached"),
    (G.BREACHED, V.MISSION_START): Step(refuse="Mission start: fence breached"),
}
del P, E, OD, S, G, V
# event -> the states with a row for it: an event no current state has a row for (the
# controller's STEPPED, every tick) is answered without building the steps
_HAS_ROW: dict[Event, frozenset[State]] = {}
for (_s, _e) in TABLE:
    _HAS_ROW[_e] = _HAS_ROW.get(_e, frozenset()) | {_s}
del _s, _e
# The controller's STEPPED comes every control tick and only these phases have a row for it,
# so the hot path (Pilot.job_control) hands it to handle() in them alone.
STEPPED_ROW_PHASES: frozenset[State] = _HAS_ROW[Event.STEPPED]
if not all(isinstance(_s, Phase) for _s in STEPPED_ROW_PHASES):
    raise TypeError("a STEPPED row outside Phase: Pilot.job_control looks at the phase only")

AUTO_PHASES = frozenset({Phase.AUTO_READY, Phase.AUTO_LIVE, Phase.AUTO_STALE})
UNDER_WAY = frozenset({Phase.PAUSED, Phase.STALE, Phase.AUTO_LIVE, Phase.AUTO_STALE})
STEPPED_PHASES = UNDER_WAY | {Phase.DONE, Phase.DONE_STALE}  # controller stepped since reset
DONE_PHASES = frozenset({Phase.DONE, Phase.DONE_STALE})


class Refused(Exception):
    """An event the current state does not take; str() is the operator's answer."""


class Driving:
    """The current state of each region; handle() applies the table."""

    def __init__(self, *states: State) -> None:
        """At start: no mission, disarmed, odometry ok, HOLD; `states` overrides regions."""
        self.phase = Phase.NO_MISSION
        self.engagement = Engagement.DISARMED
        self.odometry = Odometry.OK
        self.stop = Stop.HOLD
        self.geofence = Geofence.INSIDE
        # Told every region change (before, after, event): the one place the log hears them.
        self.on_change: Callable[[State, State, Event], None] | None = None
        for s in states:
            self._enter(s)

    @property
    def states(self) -> tuple[Phase, Engagement, Odometry, Stop, Geofence]:
        return self.phase, self.engagement, self.odometry, self.stop, self.geofence

    def refusal(self, event: Event) -> str | None:
        """The answer if the current state refuses `event` (first region first), else None."""
        for s in self.states:
            step = TABLE.get((s, event))
            if step is not None and step.refuse is not None:
                return step.refuse
        return None

    def handle(self, event: Event) -> list[str]:
        """Apply `event`; the actions to take, in region order. Raises Refused."""
        rows = _HAS_ROW.get(event)
        states = self.states  # every region: one added later can't be missed here
        if rows is None or rows.isdisjoint(states):
            return []
        steps = [TABLE.get((s, event)) for s in states]
        for step in steps:
            if step is not None and step.refuse is not None:
                raise Refused(step.refuse)
        actions = []
        for step, now in zip(steps, states):
            if step is None:
                continue
            if step.to is not None:
                if step.to is not now and self.on_change is not None:
                    self.on_change(now, step.to, event)
                self._enter(step.to)
            if step.action is not None:
                actions.append(step.action)
        return actions

    def _enter(self, s: State) -> None:
        if isinstance(s, Phase):
            self.phase = s
        elif isinstance(s, Engagement):
            self.engagement = s
        elif isinstance(s, Odometry):
            self.odometry = s
        elif isinstance(s, Stop):
            self.stop = s
        else:
            self.geofence = s

    # ---- what the rest of the service reads
    @property
    def armed(self) -> bool:
        return self.engagement is Engagement.ARMED

    @property
    def auto(self) -> bool:
        return self.phase in AUTO_PHASES

    @property
    def mode(self) -> int:
        if self.phase in AUTO_PHASES and self.engagement in (Engagement.DISARMED, Engagement.ARMED):
            return modes.AUTO
        return modes.GUIDED if self.stop is Stop.GUIDED else modes.HOLD

    @property
    def driving(self) -> bool:
        return self.engagement is Engagement.ARMED and self.phase in AUTO_PHASES

    @property
    def has_mission(self) -> bool:
        return self.phase is not Phase.NO_MISSION

    @property
    def mission_done(self) -> bool:
        return self.phase in DONE_PHASES

    @property
    def stepped(self) -> bool:
        """The controller has been stepped since its last reset."""
        return self.phase in STEPPED_PHASES

    @property
    def under_way(self) -> bool:
        """A mission is driving, or paused in HOLD / by an odometry gap."""
        return self.phase in UNDER_WAY

    @property
    def odom_lost(self) -> bool:
        return self.odometry is Odometry.LOST
