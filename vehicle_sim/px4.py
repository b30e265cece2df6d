"""How the vehicle looks to MAVLink tools: PX4's flight modes, mode flags and landed states.

PX4 offboard is the closest real autopilot to what this vehicle does (an outside computer streams
attitude targets), so the vehicle presents itself as PX4 (MAV_AUTOPILOT_PX4) and MAVSDK,
QGroundControl and pymavlink decode its modes as they would a real PX4's.

Two things decide the mode flown: the failsafe state machine (failsafe/monitor.py, the authority
for EDGE / HOLD / LAND / LANDED) and an onboard mode a ground station asked for by command
(`Requested`: take-off, loiter, land, or "offboard"). While an onboard mode is requested the
vehicle flies it and the failsafe is parked in IDLE (no edge link to watch: PX4 too watches the
offboard link only in OFFBOARD). Pure functions; no I/O.
"""

from __future__ import annotations

import math
from enum import StrEnum

from failsafe.monitor import Mode
from mavlink_bridge.messages import (
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_LANDING,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_LANDED_STATE_TAKEOFF,
    MAV_MODE_FLAG_AUTO_ENABLED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_GUIDED_ENABLED,
    MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_MODE_FLAG_STABILIZE_ENABLED,
)

# PX4 main modes (px4_custom_mode.h) and the AUTO sub modes we fly.
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_OFFBOARD = 6
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_LAND = 6


def custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


POSCTL = custom_mode(MAIN_POSCTL)
OFFBOARD = custom_mode(MAIN_OFFBOARD)
AUTO_TAKEOFF = custom_mode(MAIN_AUTO, SUB_AUTO_TAKEOFF)
AUTO_LOITER = custom_mode(MAIN_AUTO, SUB_AUTO_LOITER)
AUTO_MISSION = custom_mode(MAIN_AUTO, SUB_AUTO_MISSION)
AUTO_LAND = custom_mode(MAIN_AUTO, SUB_AUTO_LAND)

NAMES = {
    POSCTL: "POSCTL",
    OFFBOARD: "OFFBOARD",
    AUTO_TAKEOFF: "AUTO.TAKEOFF",
    AUTO_LOITER: "AUTO.LOITER",
    AUTO_MISSION: "AUTO.MISSION",
    AUTO_LAND: "AUTO.LAND",
}


class Requested(StrEnum):
    """An onboard mode a ground station asked for; NONE = the failsafe alone decides."""

    NONE = "NONE"
    OFFBOARD = "OFFBOARD"  # a PX4-style client selected offboard: its setpoints fly
    TAKEOFF = "TAKEOFF"
    LOITER = "LOITER"
    LAND = "LAND"
    MISSION = "MISSION"  # the uploaded mission, flown on board (vehicle_sim/auto_mission.py)


# The failsafe's modes as PX4 modes: the edge flying is offboard, the failsafe hold is a loiter,
# its ride-through on the edge's plan is AUTO.MISSION (PX4 flying a stored path on its own);
# its landing is AUTO.LAND; armed or not on the ground waiting, the vehicle idles in POSCTL
# (PX4's default mode; there is no stick input here, so it is only ever shown on the ground).
FAILSAFE_MODE = {
    Mode.DISARMED: POSCTL,
    Mode.IDLE: POSCTL,
    Mode.EDGE: OFFBOARD,
    Mode.RIDE_THROUGH: AUTO_MISSION,
    Mode.HOLD: AUTO_LOITER,
    Mode.LAND: AUTO_LAND,
    Mode.LANDED: AUTO_LAND,
}
REQUESTED_MODE = {
    Requested.TAKEOFF: AUTO_TAKEOFF,
    Requested.LOITER: AUTO_LOITER,
    Requested.LAND: AUTO_LAND,
    Requested.MISSION: AUTO_MISSION,
}


def flight_mode(fs_mode: Mode, requested: Requested) -> int:
    """The custom_mode flown: a requested onboard mode wins, else the failsafe's mode."""
    return REQUESTED_MODE.get(requested, FAILSAFE_MODE[fs_mode])


def base_mode(mode: int, armed: bool) -> int:
    """HEARTBEAT.base_mode as PX4's commander sets it for that custom mode."""
    flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    if mode == POSCTL:
        flags |= (
            MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            | MAV_MODE_FLAG_STABILIZE_ENABLED
            | MAV_MODE_FLAG_GUIDED_ENABLED
        )
    else:  # AUTO.* and OFFBOARD
        flags |= (
            MAV_MODE_FLAG_AUTO_ENABLED
            | MAV_MODE_FLAG_STABILIZE_ENABLED
            | MAV_MODE_FLAG_GUIDED_ENABLED
        )
    return flags


def landed_state(mode: int, armed: bool, landed: bool) -> int:
    """EXTENDED_SYS_STATE.landed_state."""
    if armed and mode == AUTO_TAKEOFF:
        return MAV_LANDED_STATE_TAKEOFF
    if not armed or landed:
        return MAV_LANDED_STATE_ON_GROUND
    if mode == AUTO_LAND:
        return MAV_LANDED_STATE_LANDING
    return MAV_LANDED_STATE_IN_AIR


def parse_set_mode(params: tuple[float, ...]) -> int | None:
    """DO_SET_MODE (param1 base mode, param2 PX4 main mode, param3 sub mode) -> the custom_mode
    asked for, or None if it does not name a custom mode. OFFBOARD ignores the sub mode."""
    base, main, sub = params[0], params[1], params[2]
    if not (math.isfinite(base) and math.isfinite(main)):
        return None
    if not (int(base) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
        return None
    main_i = int(main)
    sub_i = int(sub) if math.isfinite(sub) else 0  # NaN sub mode = none
    if main_i == MAIN_OFFBOARD:
        return OFFBOARD
    if main_i == MAIN_POSCTL:
        return POSCTL
    return custom_mode(main_i, sub_i if main_i == MAIN_AUTO else 0)
