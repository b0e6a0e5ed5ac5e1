"""The local NED frame about the vehicle's GPS_GLOBAL_ORIGIN: flat earth with the WGS84 equatorial radius."""

from __future__ import annotations

import math
from dataclasses import dataclass

#: WGS84 equatorial radius [m] (flat earth about the origin).
EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class Origin:
    """The local NED frame's origin (GPS_GLOBAL_ORIGIN); ``alt_m`` AMSL [m]."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin) -> tuple[float, float, float]:
    """(north, east, down) [m] of a point (alt AMSL) relative to ``origin``; flat earth, WGS84 a."""
    dlat = math.radians(lat_deg - origin.lat_deg)
    dlon = math.radians((lon_deg - origin.lon_deg + 180.0) % 360.0 - 180.0)
    coslat = max(math.cos(math.radians(origin.lat_deg)), 1e-9)
    return dlat * EARTH_RADIUS_M, dlon * EARTH_RADIUS_M * coslat, -(alt_m - origin.alt_m)


def ned_to_geodetic(n: float, e: float, d: float, origin: Origin) -> tuple[float, float, float]:
    """Inverse of :func:`geodetic_to_ned`: (lat [deg], lon [deg], alt AMSL [m])."""
    coslat = max(math.cos(math.radians(origin.lat_deg)), 1e-9)
    lat = origin.lat_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = origin.lon_deg + math.degrees(e / (EARTH_RADIUS_M * coslat))
    lon = (lon + 180.0) % 360.0 - 180.0
    return lat, lon, origin.alt_m - d
