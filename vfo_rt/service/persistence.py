"""What the service keeps across restarts: its parameters, its mission and its fence, in a state
directory (atomic files, written by a background thread so the loop never waits on disk)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vfo_rt.core.geo import valid_origin
from vfo_rt.io.state_store import BackgroundSaver, StateStore
from vfo_rt.mavlink.mission_server import MissionRejected
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mission.items import MissionItem, item_dicts
from vfo_rt.mission.route import Route

log = logging.getLogger("vfo_rt.service.persistence")

Origin = tuple[float, float]


class Persistence:
    """state_dir None: nothing is loaded or saved."""

    def __init__(self, state_dir: Path | None) -> None:
        self.store = StateStore(state_dir) if state_dir else None
        self._saver = BackgroundSaver(self.store) if self.store is not None else None

    def load_params(self, params: ParamStore) -> None:
        if self.store is None:
            return
        saved = self.store.load("params")
        if isinstance(saved, dict):
            for problem in params.load(saved):
                log.warning("stored parameters: %s", problem)

    def save_params(self, params: ParamStore) -> None:
        self._save("params", params.snapshot())

    def save_mission(self, items: list[MissionItem], current: int, origin: Origin | None) -> None:
        if self._saver is not None:  # with --no-state, not even the snapshot
            self._save("mission", {"items": item_dicts(items), "current": current,
                                   "origin": origin})

    def load_mission(self, validate: Callable[[list[MissionItem]], Route],
                     set_origin: Callable[[Origin | None], None]
                     ) -> tuple[list[MissionItem], int, Route] | None:
        """The stored mission (items, current seq, its route), or None. The stored origin
        goes to set_origin first: validate() plans with it until the firmware tells its own."""
        if self.store is None:
            return None
        saved = self.store.load("mission")
        if not isinstance(saved, dict):
            return None
        try:
            items, latlon = _items_and_origin(saved)
            set_origin(latlon)
            current = int(saved.get("current", 0))
            route = validate(items)
        except (TypeError, ValueError, IndexError, MissionRejected) as exc:
            log.warning("stored mission not restored: %s", exc)
            return None
        return items, current, route

    def save_fence(self, items: list[MissionItem], origin: Origin | None) -> None:
        """The fence items (MAV_MISSION_TYPE_FENCE) and the origin they were built about."""
        if self._saver is not None:
            self._save("fence", {"items": item_dicts(items), "origin": origin})

    def load_fence(self) -> tuple[list[MissionItem], Origin | None] | None:
        """The stored fence (items, origin), or None (none stored, or a damaged file)."""
        if self.store is None:
            return None
        saved = self.store.load("fence")
        if not isinstance(saved, dict):
            return None
        try:
            items, latlon = _items_and_origin(saved)
        except (TypeError, ValueError, IndexError) as exc:
            log.warning("stored fence not restored: %s", exc)
            return None
        return items, latlon

    def _save(self, name: str, obj: Any) -> None:
        if self._saver is not None:
            self._saver.save(name, obj)

    def close(self) -> None:
        if self._saver is not None:
            self._saver.close()


def _items_and_origin(saved: dict) -> tuple[list[MissionItem], Origin | None]:
    """A stored plan's items and origin; raises TypeError/ValueError/IndexError when damaged.
    An invalid origin reads as none: wait for the firmware's."""
    origin = saved.get("origin")
    latlon = (float(origin[0]), float(origin[1])) if origin else None
    if latlon is not None and not valid_origin(*latlon):
        latlon = None
    return [MissionItem(**d) for d in saved.get("items", [])], latlon
