"""The vehicle's position on the globe as MAVLink messages: GLOBAL_POSITION_INT, GPS_RAW_INT and
HOME_POSITION, about the local NED origin (the configured home; geometry/geodetic.py converts).
Pure functions; no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from geometry import rotation
from geometry.geodetic import Origin, e7, ned_to_geodetic
from mavlink_bridge.messages import (
    GPS_FIX_TYPE_3D_FIX,
    GPS_FIX_TYPE_NO_FIX,
    MSG_ID_GPS_RAW_INT,
    GlobalPositionInt,
    GpsRawInt,
    HomePosition,
)
from vehicle_sim import dynamics

__all__ = ["Origin", "global_message", "global_position", "gps_raw", "home_position"]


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


def global_message(
    msg_id: int, t_s: float, truth: np.ndarray, estimate, home_ned: np.ndarray, origin: Origin,
    gps_ok: bool,
) -> GlobalPositionInt | GpsRawInt | None:  # fmt: skip
    """GPS_RAW_INT (the receiver sees the true position; no fix if it failed) or
    GLOBAL_POSITION_INT (the estimate `estimate` = (p, v, q); none without GPS)."""
    if msg_id == MSG_ID_GPS_RAW_INT:
        return gps_raw(
            int(round(t_s * 1e6)), truth[dynamics.POS], truth[dynamics.VEL], origin, gps_ok
        )
    if not gps_ok:
        return None
    p, v, q = estimate
    yaw = rotation.quat_to_euler(q)[2]
    return global_position(int(round(t_s * 1000)), p, v, yaw, home_ned, origin)
