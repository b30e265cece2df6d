"""TRAJECTORY_REPRESENTATION_WAYPOINTS <-> `TrajectoryWaypoints` (the edge's plan), for the
codec (mavlink_bridge/codec.py): five slots on the wire, the unused ones NaN."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.messages import TRAJECTORY_MAX_POINTS, TrajectoryWaypoints

_UINT64_MAX = 2**64 - 1
_UINT16_MAX = 2**16 - 1
_NAN = float("nan")


def trajectory_encode(m: mavlink2.MAVLink, msg: TrajectoryWaypoints) -> mavlink2.MAVLink_message:
    """Points beyond the message's five are dropped; unused slots are NaN (MAVLink: unused),
    the command ids UINT16_MAX (not a mission item)."""
    n = min(len(msg.pos_ned_m), TRAJECTORY_MAX_POINTS)

    def axis(rows: tuple[tuple[float, float, float], ...], i: int) -> list[float]:
        return [float(r[i]) for r in rows[:n]] + [_NAN] * (TRAJECTORY_MAX_POINTS - n)

    yaw = [float(y) for y in msg.yaw_rad[:n]] + [_NAN] * (TRAJECTORY_MAX_POINTS - n)
    return m.trajectory_representation_waypoints_encode(
        max(0, min(_UINT64_MAX, int(msg.time_usec))), n,
        axis(msg.pos_ned_m, 0), axis(msg.pos_ned_m, 1), axis(msg.pos_ned_m, 2),
        axis(msg.vel_ned_mps, 0), axis(msg.vel_ned_mps, 1), axis(msg.vel_ned_mps, 2),
        axis(msg.acc_ned_mps2, 0), axis(msg.acc_ned_mps2, 1), axis(msg.acc_ned_mps2, 2),
        yaw, [0.0] * TRAJECTORY_MAX_POINTS, [_UINT16_MAX] * TRAJECTORY_MAX_POINTS,
    )  # fmt: skip


def trajectory_decode(m: mavlink2.MAVLink_message) -> TrajectoryWaypoints:
    n = max(0, min(int(m.valid_points), TRAJECTORY_MAX_POINTS))

    def rows(x: list, y: list, z: list) -> tuple[tuple[float, float, float], ...]:
        return tuple((float(x[i]), float(y[i]), float(z[i])) for i in range(n))

    return TrajectoryWaypoints(
        time_usec=int(m.time_usec),
        pos_ned_m=rows(m.pos_x, m.pos_y, m.pos_z),
        vel_ned_mps=rows(m.vel_x, m.vel_y, m.vel_z),
        acc_ned_mps2=rows(m.acc_x, m.acc_y, m.acc_z),
        yaw_rad=tuple(float(m.pos_yaw[i]) for i in range(n)),
    )
