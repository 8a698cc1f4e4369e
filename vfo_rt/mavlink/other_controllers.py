"""Another onboard controller commanding the same firmware (sans-IO).

Two controllers on one rover fight: each sends its own setpoints and the firmware follows
whichever came last. On a shared firmware link (a MAVLink router, a UDP broadcast) we can see
the other one: a component-191 (onboard computer) heartbeat from a system that is not us, or
SET_POSITION_TARGET_* messages to the firmware that we did not send.

`OtherControllers.see()` takes every message from the firmware link; `expire()` ends an
episode when that source has been silent EPISODE_GAP_S. Each finding is reported once per
episode and kind, as (warning, text) in `reports`, which the caller empties.
"""

from __future__ import annotations

from typing import Any

COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER, the component a controller speaks as
EPISODE_GAP_S = 5.0  # silent this long: the other controller is gone (a new sighting warns again)
SETPOINTS = frozenset({"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"})
HEARTBEAT, SETPOINT = "heartbeat", "setpoints"


class OtherControllers:
    def __init__(self, sysid: int, fw_sysid: int, own_compid: int = COMPANION_COMPID) -> None:
        self.own = (sysid, own_compid)
        self.fw_sysid = fw_sysid
        self.seen: dict[tuple[int, int], float] = {}  # source -> last sighting (wall s)
        self._told: dict[tuple[int, int], set[str]] = {}  # source -> kinds told this episode
        self.reports: list[tuple[bool, str]] = []  # (warning?, text); the caller clears it

    def see(self, msg: Any, now_s: float) -> None:
        """One message from the firmware link (cheap for the ordinary ones)."""
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != COMPANION_COMPID or msg.get_srcSystem() == self.own[0]:
                return
            kind = HEARTBEAT
        elif t in SETPOINTS:
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src == self.own or msg.target_system not in (0, self.fw_sysid):
                return
            kind = SETPOINT
        else:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self.seen[src] = now_s
        told = self._told.setdefault(src, set())
        if kind in told:
            return
        told.add(kind)
        who = f"sys {src[0]} comp {src[1]}"
        if kind == HEARTBEAT:
            text = f"Another onboard controller on the firmware link: {who}"
        else:
            text = f"Setpoints to the firmware not sent by us: from {who}"
        self.reports.append((True, text))

    def expire(self, now_s: float) -> None:
        """End the episodes of sources silent for EPISODE_GAP_S."""
        if not self.seen:
            return
        for src in [s for s, t in self.seen.items() if now_s - t > EPISODE_GAP_S]:
            del self.seen[src]
            del self._told[src]
            self.reports.append(
                (False, f"Other controller sys {src[0]} comp {src[1]} silent for "
                        f"{EPISODE_GAP_S:g} s"))

    @property
    def active(self) -> bool:
        return bool(self.seen)
