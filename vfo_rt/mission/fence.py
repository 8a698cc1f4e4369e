"""The geofence: inclusion/exclusion polygons and circles from MAV_MISSION_TYPE_FENCE items
(pure geometry in local NED metres; no I/O).

Items, as the MAVLink mission protocol carries them (no home row: seq 0 is the first item):
NAV_FENCE_POLYGON_VERTEX_INCLUSION / _EXCLUSION (5001 / 5002, param1 = the polygon's vertex
count, its vertices consecutive), NAV_FENCE_CIRCLE_INCLUSION / _EXCLUSION (5003 / 5004,
param1 = radius m) and NAV_FENCE_RETURN_POINT (5000, stored and given back, not used here).
Global frames are lat/lon, converted about the origin as mission way-points are; LOCAL_NED
is metres.

Semantics as ArduPilot's (libraries/AC_Fence/AC_PolyFence_loader.cpp,
`AC_PolyFence_loader::breached`: "using intersection of inclusion areas. We are outside if we
are outside any of them", the default without FENCE_OPTIONS' INCLUSION_UNION): a point
breaches when it is outside ANY inclusion zone or inside ANY exclusion zone. A point on a
boundary is inside.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.core.geo import latlon_to_ned
from vfo_rt.mission.items import GLOBAL_FRAMES, LOCAL_FRAMES, MissionItem
from vfo_rt.mission.route import RouteError

CMD_RETURN = mav.MAV_CMD_NAV_FENCE_RETURN_POINT  # 5000
CMD_POLY_INC = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION  # 5001
CMD_POLY_EXC = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION  # 5002
CMD_CIRCLE_INC = mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION  # 5003
CMD_CIRCLE_EXC = mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION  # 5004
FENCE_COMMANDS = (CMD_POLY_INC, CMD_POLY_EXC, CMD_CIRCLE_INC, CMD_CIRCLE_EXC, CMD_RETURN)
MAX_VERTICES = 255  # ArduPilot stores a polygon's vertex count in one byte
MAX_ITEMS = 1000  # bounds the per-tick breach test and the upload check (ArduPilot's own
# fence storage holds a few hundred points)
_CHUNK = 4096  # points per block in the vectorised tests (bounds the points x edges arrays)


class FenceError(RouteError):
    """A fence that can't be taken: `result` is the MAV_MISSION_RESULT to answer with (a
    RouteError of the fence, refused in its own words)."""

    @property
    def refusal(self) -> str:
        return f"Fence rejected: {self}"


@dataclass(frozen=True, slots=True)
class Zone:
    """One polygon (xs/ys: its vertices, not closed) or circle (x, y, radius)."""

    inclusion: bool
    name: str  # "inclusion polygon 1": numbered per kind, in item order
    first_seq: int
    xs_m: tuple[float, ...] = ()
    ys_m: tuple[float, ...] = ()
    radius_m: float = 0.0  # > 0: a circle centred at (xs_m[0], ys_m[0])

    @property
    def is_circle(self) -> bool:
        return self.radius_m > 0.0

    def breaks(self, x: float, y: float) -> bool:
        """One point on the wrong side (boundary: inside), in plain floats: the per-tick
        test, cheaper than numpy's set-up for a single point."""
        if self.is_circle:
            inside = math.hypot(x - self.xs_m[0], y - self.ys_m[0]) <= self.radius_m
        else:
            inside = _inside_ring(x, y, self.xs_m, self.ys_m)
        return inside != self.inclusion

    def signed_outside_m(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Per point: how far it is on the wrong side of this zone (> 0: breach), negative
        when on the right side (the distance to the boundary), 0 on the boundary."""
        if self.is_circle:
            d = np.hypot(xs - self.xs_m[0], ys - self.ys_m[0]) - self.radius_m
        else:
            dist = _boundary_distance(xs, ys, self.xs_m, self.ys_m)
            inside = _crossing_parity(xs, ys, self.xs_m, self.ys_m) | (dist <= 1e-9)
            d = np.where(inside, -dist, dist)
        return d if self.inclusion else -d


@dataclass(frozen=True, slots=True)
class Breach:
    """Where a path first leaves the fence: sample `index` at (x_m, y_m) is the first one
    outside; `outside_m` is the farthest outside `zone` that excursion goes."""

    index: int
    x_m: float
    y_m: float
    zone: str
    outside_m: float

    def describe(self, what: str = "path") -> str:
        return (f"{what} leaves {self.zone} at ({self.x_m:.2f}, {self.y_m:.2f}) m, "
                f"{self.outside_m:.2f} m outside")


@dataclass(frozen=True, slots=True)
class Fence:
    items: tuple[MissionItem, ...] = ()
    zones: tuple[Zone, ...] = ()
    return_point: MissionItem | None = None

    @property
    def empty(self) -> bool:
        return not self.zones

    def point_breach(self, x_m: float, y_m: float) -> str | None:
        """The first zone the point (x north, y east, m) breaks, e.g. "outside inclusion
        polygon 1", or None inside the fence."""
        for z in self.zones:
            if z.breaks(x_m, y_m):
                return f"{'outside' if z.inclusion else 'inside'} {z.name}"
        return None

    def path_breach(self, xs_m: Sequence[float] | np.ndarray,
                    ys_m: Sequence[float] | np.ndarray) -> Breach | None:
        """The first sample of the path that is outside the fence, or None."""
        xs, ys = np.asarray(xs_m, float), np.asarray(ys_m, float)
        if self.empty or xs.size == 0:
            return None
        first, zone_at, depth = xs.size, -1, np.empty(0)
        for k, z in enumerate(self.zones):
            d = z.signed_outside_m(xs, ys)
            out = np.flatnonzero(d > 0.0)
            if out.size and out[0] < first:
                first, zone_at, depth = int(out[0]), k, d
        if zone_at < 0:
            return None
        back = np.flatnonzero(depth[first:] <= 0.0)  # where this excursion ends
        end = first + int(back[0]) if back.size else xs.size
        z = self.zones[zone_at]
        return Breach(first, float(xs[first]), float(ys[first]), z.name,
                      float(depth[first:end].max()))


# --- building a fence from items ---------------------------------------------------------


def _xy(it: MissionItem, origin: tuple[float, float] | None) -> tuple[float, float]:
    if it.frame in LOCAL_FRAMES:
        x, y = it.x, it.y
    elif it.frame in GLOBAL_FRAMES:
        if not math.isfinite(it.x) or not -90.0 <= it.x <= 90.0:
            raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM5_X,
                             f"latitude {it.x:g} is not a finite number in [-90, 90]")
        if not math.isfinite(it.y) or not -180.0 <= it.y <= 180.0:
            raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM6_Y,
                             f"longitude {it.y:g} is not a finite number in [-180, 180]")
        if origin is None:
            raise FenceError(it.seq, mav.MAV_MISSION_ERROR, "global frame but no origin known")
        x, y = latlon_to_ned(it.x, it.y, origin[0], origin[1])
    else:
        raise FenceError(it.seq, mav.MAV_MISSION_UNSUPPORTED_FRAME,
                         f"frame {it.frame} not supported")
    if not math.isfinite(x):
        raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM5_X, f"x {x:g} is not finite")
    if not math.isfinite(y):
        raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM6_Y, f"y {y:g} is not finite")
    return x, y


def _command_name(cmd: int) -> str:
    entry = mav.enums["MAV_CMD"].get(cmd)
    return f"{entry.name} ({cmd})" if entry is not None and entry.name else f"MAV_CMD {cmd}"


def build_fence(items: Sequence[MissionItem],
                origin_latlon: tuple[float, float] | None = None) -> Fence:
    """Check fence items and build the zones. Raises FenceError naming the item: seq out of
    order, unsupported command or frame, non-finite or out-of-range coordinates, a vertex
    count that is not the polygon's, fewer than 3 vertices, a radius <= 0, a polygon that
    crosses itself (or has no area), a second return point."""
    items = tuple(items)
    if len(items) > MAX_ITEMS:
        raise FenceError(None, mav.MAV_MISSION_NO_SPACE,
                         f"{len(items)} fence items, at most {MAX_ITEMS}")
    zones: list[Zone] = []
    counts = {(True, False): 0, (False, False): 0, (True, True): 0, (False, True): 0}
    ret: MissionItem | None = None
    k = 0
    for i, it in enumerate(items):
        if it.seq != i:
            raise FenceError(i, mav.MAV_MISSION_INVALID_SEQUENCE, f"seq {it.seq} at row {i}")
    while k < len(items):
        it = items[k]
        cmd = it.command
        if cmd in (CMD_POLY_INC, CMD_POLY_EXC):
            n = it.param1
            if not (math.isfinite(n) and n == int(n) and 3 <= n <= MAX_VERTICES):
                raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM1,
                                 f"polygon vertex count {n:g}: must be a whole 3..{MAX_VERTICES}")
            n = int(n)
            group = items[k:k + n]
            for v in group:
                if v.command != cmd or v.param1 != it.param1:
                    raise FenceError(v.seq, mav.MAV_MISSION_INVALID_PARAM1,
                                     f"vertex count inconsistent: the polygon from item "
                                     f"{it.seq} has {n} vertices, this item is not one of them")
            if len(group) < n:
                raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM1,
                                 f"polygon of {n} vertices but only {len(group)} items left")
            pts = [_xy(v, origin_latlon) for v in group]
            inc = cmd == CMD_POLY_INC
            counts[(inc, False)] += 1
            name = f"{'inclusion' if inc else 'exclusion'} polygon {counts[(inc, False)]}"
            xs, ys = _polygon_ring(pts, it.seq, name)
            zones.append(Zone(inc, name, it.seq, xs, ys))
            k += n
            continue
        if cmd in (CMD_CIRCLE_INC, CMD_CIRCLE_EXC):
            r = it.param1
            if not (math.isfinite(r) and r > 0.0):
                raise FenceError(it.seq, mav.MAV_MISSION_INVALID_PARAM1,
                                 f"circle radius {r:g} m: must be > 0")
            x, y = _xy(it, origin_latlon)
            inc = cmd == CMD_CIRCLE_INC
            counts[(inc, True)] += 1
            name = f"{'inclusion' if inc else 'exclusion'} circle {counts[(inc, True)]}"
            zones.append(Zone(inc, name, it.seq, (x,), (y,), float(r)))
        elif cmd == CMD_RETURN:
            if ret is not None:
                raise FenceError(it.seq, mav.MAV_MISSION_INVALID,
                                 f"a second return point (the first is item {ret.seq})")
            _xy(it, origin_latlon)
            ret = it
        else:
            supported = ", ".join(_command_name(c) for c in FENCE_COMMANDS)
            raise FenceError(it.seq, mav.MAV_MISSION_UNSUPPORTED,
                             f"{_command_name(cmd)} not supported in a fence; supported: "
                             f"{supported}")
        k += 1
    return Fence(items, tuple(zones), ret)


def _polygon_ring(pts: list[tuple[float, float]], seq: int,
                  name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The vertices as a ring (a repeated closing vertex dropped), refused if it crosses
    itself or has (almost) no area."""
    if len(pts) > 3 and pts[0] == pts[-1]:
        pts = pts[:-1]
    xs = np.array([p[0] for p in pts])
    ys = np.array([p[1] for p in pts])
    crossing = _self_crossing(xs, ys)
    if crossing is not None:
        a, b = crossing
        raise FenceError(seq, mav.MAV_MISSION_INVALID,
                         f"{name} crosses itself (edges {a + 1} and {b + 1})")
    area = 0.5 * abs(float(np.dot(xs, np.roll(ys, -1)) - np.dot(ys, np.roll(xs, -1))))
    span = float(max(np.ptp(xs), np.ptp(ys)))
    if not area > 1e-9 * max(span, 1.0) ** 2:
        raise FenceError(seq, mav.MAV_MISSION_INVALID, f"{name} has no area")
    return tuple(float(v) for v in xs), tuple(float(v) for v in ys)


def _self_crossing(xs: np.ndarray, ys: np.ndarray) -> tuple[int, int] | None:
    """The first pair of edges (i < j) that touch or cross, other than neighbours sharing
    their vertex; None for a simple polygon. Edge i runs from vertex i to vertex i+1."""
    n = xs.size
    ax, ay = xs, ys
    bx, by = np.roll(xs, -1), np.roll(ys, -1)
    i, j = np.triu_indices(n, 1)
    keep = (j != i + 1) & ~((i == 0) & (j == n - 1))  # neighbours share a vertex
    i, j = i[keep], j[keep]

    def orient(px, py, qx, qy, rx, ry):  # sign of the turn p -> q -> r
        return np.sign((qx - px) * (ry - py) - (qy - py) * (rx - px))

    o1 = orient(ax[i], ay[i], bx[i], by[i], ax[j], ay[j])
    o2 = orient(ax[i], ay[i], bx[i], by[i], bx[j], by[j])
    o3 = orient(ax[j], ay[j], bx[j], by[j], ax[i], ay[i])
    o4 = orient(ax[j], ay[j], bx[j], by[j], bx[i], by[i])
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)

    def on_seg(px, py, qx, qy, rx, ry):  # r on segment p-q, given collinear
        return ((np.minimum(px, qx) <= rx) & (rx <= np.maximum(px, qx))
                & (np.minimum(py, qy) <= ry) & (ry <= np.maximum(py, qy)))

    touch = (((o1 == 0) & on_seg(ax[i], ay[i], bx[i], by[i], ax[j], ay[j]))
             | ((o2 == 0) & on_seg(ax[i], ay[i], bx[i], by[i], bx[j], by[j]))
             | ((o3 == 0) & on_seg(ax[j], ay[j], bx[j], by[j], ax[i], ay[i]))
             | ((o4 == 0) & on_seg(ax[j], ay[j], bx[j], by[j], bx[i], by[i])))
    bad = np.flatnonzero(proper | touch)
    if bad.size == 0:
        return None
    return int(i[bad[0]]), int(j[bad[0]])


# --- point tests ---------------------------------------------------------------------------


def _inside_ring(x: float, y: float, px: Sequence[float], py: Sequence[float]) -> bool:
    """Crossing number for one point; on an edge counts as inside."""
    odd = False
    n = len(px)
    ax, ay = px[-1], py[-1]
    for k in range(n):
        bx, by = px[k], py[k]
        ex, ey = bx - ax, by - ay
        len2 = ex * ex + ey * ey
        t = ((x - ax) * ex + (y - ay) * ey) / len2 if len2 > 0.0 else 0.0
        t = min(1.0, max(0.0, t))
        if math.hypot(x - ax - t * ex, y - ay - t * ey) <= 1e-9:
            return True
        if (ay > y) != (by > y) and x < ax + (y - ay) * ex / ey:
            odd = not odd
        ax, ay = bx, by
    return odd


def _crossing_parity(xs: np.ndarray, ys: np.ndarray, px: Sequence[float],
                     py: Sequence[float]) -> np.ndarray:
    """Crossing-number test, points x edges in blocks (a boundary point may fall either
    way: the caller adds the points on an edge)."""
    ax, ay = np.asarray(px), np.asarray(py)
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    out = np.empty(xs.size, bool)
    for s in range(0, xs.size, _CHUNK):
        x = xs[s:s + _CHUNK, None]
        y = ys[s:s + _CHUNK, None]
        straddle = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = ax + (y - ay) * (bx - ax) / (by - ay)
        odd = np.count_nonzero(straddle & (x < x_cross), axis=1) % 2 == 1
        out[s:s + _CHUNK] = odd
    return out


def _boundary_distance(xs: np.ndarray, ys: np.ndarray, px: Sequence[float],
                       py: Sequence[float]) -> np.ndarray:
    """Distance from each point to the polygon's boundary (its closest edge)."""
    ax, ay = np.asarray(px), np.asarray(py)
    ex, ey = np.roll(ax, -1) - ax, np.roll(ay, -1) - ay
    len2 = ex * ex + ey * ey
    out = np.empty(xs.size)
    for s in range(0, xs.size, _CHUNK):
        dx = xs[s:s + _CHUNK, None] - ax
        dy = ys[s:s + _CHUNK, None] - ay
        t = np.clip((dx * ex + dy * ey) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
        out[s:s + _CHUNK] = np.hypot(dx - t * ex, dy - t * ey).min(axis=1)
    return out
