"""Local NED <-> latitude/longitude, flat-earth (equirectangular) about a home point.

Good to well under a centimetre over the few hundred metres a rover mission spans, which is all
the simulator and the service need; not meant for long distances or near the poles.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius
_MAX_ABS_LAT_DEG = 89.9  # beyond this the east scale cos(lat0) degenerates


def valid_origin(lat_deg: float, lon_deg: float) -> bool:
    """May this point be a home / local origin here (finite, not at a pole, lon in range)?"""
    return abs(lat_deg) <= _MAX_ABS_LAT_DEG and abs(lon_deg) <= 180.0  # False for NaN too


def _east_scale(lat0_deg: float) -> float:
    if not abs(lat0_deg) <= _MAX_ABS_LAT_DEG:  # also rejects NaN
        raise ValueError(f"home latitude {lat0_deg!r} too close to a pole (or not finite)")
    return EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))


def _wrap_180(deg: float) -> float:
    """Wrap to [-180, 180), so a home near the antimeridian still gives short offsets."""
    if -180.0 <= deg < 180.0:
        return deg  # the usual case, left untouched: the modulo would cost precision
    return (deg + 180.0) % 360.0 - 180.0


def ned_to_latlon(
    north_m: float, east_m: float, lat0_deg: float, lon0_deg: float
) -> tuple[float, float]:
    """Local north/east offsets (m) from home -> (latitude, longitude) in degrees."""
    scale = _east_scale(lat0_deg)
    lat = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = _wrap_180(lon0_deg + math.degrees(east_m / scale))
    return lat, lon


def latlon_to_ned(
    lat_deg: float, lon_deg: float, lat0_deg: float, lon0_deg: float
) -> tuple[float, float]:
    """(latitude, longitude) in degrees -> local (north, east) offsets (m) from home."""
    scale = _east_scale(lat0_deg)
    north = math.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    east = math.radians(_wrap_180(lon_deg - lon0_deg)) * scale
    return north, east
