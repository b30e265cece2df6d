"""The vehicle's local NED frame on the globe: its origin is the configured home (latitude,
longitude, altitude AMSL; PX4 SITL's default home by default), and the conversions are pymap3d's
(WGS-84), not hand-written. Pure functions; no I/O.

The altitude is treated as AMSL throughout (the geoid's offset from the ellipsoid is constant
over the few hundred metres a flight covers, so relative heights are exact).
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d

from mavlink_bridge.messages import (
    GPS_FIX_TYPE_3D_FIX,
    GPS_FIX_TYPE_NO_FIX,
    GlobalPositionInt,
    GpsRawInt,
    HomePosition,
)

Origin = tuple[float, float, float]  # (lat deg, lon deg, alt m AMSL) of NED (0, 0, 0)


def ned_to_geodetic(pos_ned_m, origin: Origin) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a NED point."""
    n, e, d = (float(c) for c in pos_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *origin)
    return float(lat), float(lon), float(alt)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin) -> np.ndarray:
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, *origin)
    return np.array([float(n), float(e), float(d)])


def e7(deg: float) -> int:
    return int(round(deg * 1e7))


def global_position(
    t_ms: int, pos_ned_m, vel_ned_mps, yaw_rad: float, home_ned: np.ndarray, origin: Origin
) -> GlobalPositionInt:
    lat, lon, alt = ned_to_geodetic(pos_ned_m, origin)
    rel_mm = int(round((home_ned[2] - float(pos_ned_m[2])) * 1000))
    vel = tuple(int(round(float(v) * 100)) for v in vel_ned_mps)
    hdg = int(round(math.degrees(yaw_rad) * 100)) % 36000
    return GlobalPositionInt(t_ms, e7(lat), e7(lon), int(round(alt * 1000)), rel_mm, vel, hdg)  # type: ignore[arg-type]


def gps_raw(t_us: int, pos_ned_m, vel_ned_mps, origin: Origin, fix: bool) -> GpsRawInt:
    """The receiver's report: a 3D fix with 10 satellites, or none (a failed GPS)."""
    if not fix:
        return GpsRawInt(t_us, GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 9999, 9999, 0, 0, 0, 0, 0)
    lat, lon, alt = ned_to_geodetic(pos_ned_m, origin)
    vn, ve = float(vel_ned_mps[0]), float(vel_ned_mps[1])
    cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000
    return GpsRawInt(
        t_us, GPS_FIX_TYPE_3D_FIX, e7(lat), e7(lon), int(round(alt * 1000)),
        vel_cmps=int(round(math.hypot(vn, ve) * 100)), cog_cdeg=cog,
    )  # fmt: skip


def home_position(home_ned: np.ndarray, origin: Origin, t_us: int) -> HomePosition:
    lat, lon, alt = ned_to_geodetic(home_ned, origin)
    return HomePosition(
        tuple(float(c) for c in home_ned),  # type: ignore[arg-type]
        time_usec=t_us,
        lat_e7=e7(lat),
        lon_e7=e7(lon),
        alt_mm=int(round(alt * 1000)),
    )
