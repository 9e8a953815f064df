"""NED metres from a geodetic origin to WGS84 latitude and longitude, and back.

North and east scaled by the WGS84 radii of curvature at the origin's latitude (meridian and
prime vertical). Against the exact conversion of the NED tangent plane through ECEF, at the
default origin (63.4 N) the difference is 3.5 mm 100 m from the origin, 14 mm at 200 m and
87 mm at 500 m (it grows with the square of the distance): well under a hull's length over any
shipped scenario, and Foxglove's map tiles are coarser still. :func:`geodetic_to_ned` inverts
:func:`ned_to_geodetic` exactly, so a recorded position converts back to the run's to
floating-point precision.
"""

from __future__ import annotations

import math

# Trondheim harbour: the canal at Ravnkloa, where milliAmpere has carried passengers
DEFAULT_ORIGIN = (63.43390, 10.39260)
WGS84_A = 6378137.0  # semi-major axis, m
WGS84_E2 = 6.69437999014e-3  # first eccentricity squared


def radii(lat0_deg: float) -> tuple[float, float]:
    """WGS84 meridian and prime-vertical radii of curvature at ``lat0_deg`` (metres)."""
    s = math.sin(math.radians(lat0_deg))
    w = 1.0 - WGS84_E2 * s * s
    return WGS84_A * (1.0 - WGS84_E2) / w**1.5, WGS84_A / math.sqrt(w)


def ned_to_geodetic(north: float, east: float, origin=DEFAULT_ORIGIN) -> tuple[float, float]:
    r_m, r_n = radii(origin[0])
    lat = origin[0] + math.degrees(north / r_m)
    lon = origin[1] + math.degrees(east / (r_n * math.cos(math.radians(origin[0]))))
    return lat, lon


def geodetic_to_ned(lat: float, lon: float, origin=DEFAULT_ORIGIN) -> tuple[float, float]:
    r_m, r_n = radii(origin[0])
    return math.radians(lat - origin[0]) * r_m, math.radians(lon - origin[1]) * r_n * math.cos(math.radians(origin[0]))
