"""A local NED frame on the globe: conversions between NED metres about an origin (lat deg,
lon deg, alt m AMSL) and WGS-84 coordinates, with pymap3d (not hand-written). Pure functions.

The altitude is treated as AMSL throughout (the geoid's offset from the ellipsoid is constant
over the few hundred metres a flight covers, so relative heights are exact).
"""

from __future__ import annotations

import numpy as np
import pymap3d

Origin = tuple[float, float, float]  # (lat deg, lon deg, alt m AMSL) of NED (0, 0, 0)


def ned_to_geodetic(pos_ned_m, origin: Origin) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a NED point."""
    n, e, d = (float(c) for c in pos_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *origin)
    return float(lat), float(lon), float(alt)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin) -> np.ndarray:
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, *origin)
    return np.array([float(n), float(e), float(d)])


def origin_of(home_lat_deg: float, home_lon_deg: float, home_alt_m: float, home_ned) -> Origin:
    """The origin of a NED frame, from a point known both ways (HOME_POSITION's)."""
    n, e, d = (float(c) for c in home_ned)
    return ned_to_geodetic((-n, -e, -d), (home_lat_deg, home_lon_deg, home_alt_m))


def e7(deg: float) -> int:
    """Degrees as MAVLink's 1e-7 degree integers."""
    return int(round(deg * 1e7))


def item_ned(
    lat_e7: int, lon_e7: int, z_m: float, relative_alt: bool, home_ned, origin: Origin
) -> np.ndarray:
    """The NED point of a MAVLink mission item (MISSION_ITEM_INT x, y, z): z is metres above
    home in a *_RELATIVE_ALT frame, else metres AMSL."""
    lat, lon = lat_e7 / 1e7, lon_e7 / 1e7
    if relative_alt:
        n, e, _ = geodetic_to_ned(lat, lon, origin[2], origin)
        return np.array([n, e, float(home_ned[2]) - z_m])
    return geodetic_to_ned(lat, lon, z_m, origin)
