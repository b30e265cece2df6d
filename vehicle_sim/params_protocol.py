"""The MAVLink parameter protocol over the vehicle's and the failsafe's settings. Pure: no I/O.

PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET come in, PARAM_VALUE (and a STATUSTEXT when a
set is refused) go out. A set is validated by the same rules as the config files: the new value
is put into the frozen settings dataclass with dataclasses.replace, so its __post_init__ decides;
a refused set keeps the old value and answers with it, as PX4 does, plus a STATUSTEXT saying why.

Names follow PX4's where PX4 has the same setting (GF_*, MIS_TAKEOFF_ALT, MPC_*), so that tools
that know PX4 find them; the failsafe's own settings are FS_*. INT32 values are packed into the
float bytewise (PX4's convention, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Callable
from dataclasses import dataclass

from failsafe.monitor import FailsafeConfig
from mavlink_bridge.messages import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    Message,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    StatusText,
)
from vehicle_sim.settings import VehicleConfig

MAV_SEVERITY_WARNING = 4


@dataclass(frozen=True)
class Settings:
    """Everything a parameter can read or change."""

    vehicle: VehicleConfig
    failsafe: FailsafeConfig


@dataclass(frozen=True)
class Param:
    name: str  # <= 16 characters (MAVLink's param_id)
    param_type: int  # MAV_PARAM_TYPE_REAL32 or MAV_PARAM_TYPE_INT32
    get: Callable[[Settings], float]
    # Settings with the new value; raises ValueError (from __post_init__) if it is not allowed.
    # None = read-only.
    put: Callable[[Settings, float], Settings] | None
    doc: str


def _fs(field: str, cast: type = float) -> tuple[Callable, Callable]:
    def get(s: Settings) -> float:
        return getattr(s.failsafe, field)

    def put(s: Settings, v: float) -> Settings:
        return dataclasses.replace(s, failsafe=dataclasses.replace(s.failsafe, **{field: cast(v)}))

    return get, put


def _veh(field: str) -> tuple[Callable, Callable]:
    def get(s: Settings) -> float:
        return getattr(s.vehicle, field)

    def put(s: Settings, v: float) -> Settings:
        return dataclasses.replace(s, vehicle=dataclasses.replace(s.vehicle, **{field: float(v)}))

    return get, put


def _hold(field: str) -> tuple[Callable, Callable]:
    def get(s: Settings) -> float:
        return getattr(s.vehicle.hold, field)

    def put(s: Settings, v: float) -> Settings:
        hold = dataclasses.replace(s.vehicle.hold, **{field: float(v)})
        return dataclasses.replace(s, vehicle=dataclasses.replace(s.vehicle, hold=hold))

    return get, put


REAL, INT = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32
PARAMS: tuple[Param, ...] = (
    Param("FS_LINK_TO_S", REAL, *_fs("link_timeout_s"), "EDGE -> HOLD without commands, s"),
    Param("FS_HOLD_TO_S", REAL, *_fs("hold_timeout_s"), "HOLD -> LAND after, s"),
    Param("FS_RECOVER_S", REAL, *_fs("recover_s"), "HOLD -> EDGE after streaming, s"),
    Param("FS_RECOV_GAP_S", REAL, *_fs("recover_gap_s"), "gap restarting the recover count, s"),
    Param("FS_HANDBACK_S", REAL, *_fs("handback_s"), "HOLD -> EDGE blend time, s"),
    Param("FS_INV_STREAK", INT, *_fs("max_invalid_streak", int), "refused in a row -> HOLD"),
    Param("FS_CMD_AGE_S", REAL, *_fs("max_command_age_s"), "stale command age, s"),
    Param("GF_MAX_HOR_DIST", REAL, *_fs("geofence_radius_m"), "geofence radius, m"),
    Param("GF_MAX_VER_DIST", REAL, *_fs("geofence_max_alt_m"), "geofence height, m"),
    Param("FS_FENCE_LOOK_S", REAL, *_fs("fence_lookahead_s"), "hand-back fence look-ahead, s"),
    Param("FS_FLAP_WIN_S", REAL, *_fs("flap_window_s"), "re-HOLD within: timer runs on, s"),
    Param("MIS_TAKEOFF_ALT", REAL, *_veh("takeoff_alt_m"), "default take-off height, m"),
    Param("MPC_TKO_SPEED", REAL, *_veh("takeoff_speed_mps"), "take-off climb rate, m/s"),
    Param("MPC_LAND_SPEED", REAL, *_hold("land_speed_mps"), "onboard land speed, m/s"),
    # Read-only: hover thrust is a property of the airframe (the truth model's), which the hold
    # controller must match exactly (VehicleConfig checks it); changing it is not a tuning knob.
    Param("MPC_THR_HOVER", REAL, lambda s: s.vehicle.params.hover_thrust, None, "hover thrust"),
    Param("SIM_TELEM_HZ", REAL, *_veh("telemetry_rate_hz"), "default telemetry rate, Hz"),
)
BY_NAME = {p.name: i for i, p in enumerate(PARAMS)}
assert all(len(p.name) <= 16 for p in PARAMS)


def to_wire(value: float, param_type: int) -> float:
    """A parameter value as PARAM_VALUE's float: INT32 bits packed bytewise (PX4)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def from_wire(value: float, param_type: int) -> float:
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def _short(reason: str) -> str:
    """'link_timeout_s must be in [..]' -> 'must be in [..]': the param name says which field,
    and STATUSTEXT holds only 50 characters."""
    head, _, rest = reason.partition(" ")
    return rest if head.isidentifier() and rest.startswith("must") else reason


def param_value(settings: Settings, index: int) -> ParamValue:
    p = PARAMS[index]
    return ParamValue(
        p.name, to_wire(p.get(settings), p.param_type), p.param_type, len(PARAMS), index
    )


def current_value(name: str, settings: Settings) -> list[ParamValue]:
    """The parameter's current value (for a set that was refused before it was tried)."""
    index = BY_NAME.get(name)
    return [] if index is None else [param_value(settings, index)]


def handle(
    msg: ParamRequestList | ParamRequestRead | ParamSet, settings: Settings
) -> tuple[Settings, list[Message]]:
    """One parameter request: the settings after it and the replies to send."""
    match msg:
        case ParamRequestList():
            return settings, [param_value(settings, i) for i in range(len(PARAMS))]
        case ParamRequestRead():
            if msg.param_index >= 0:
                index = msg.param_index if msg.param_index < len(PARAMS) else None
            else:
                index = BY_NAME.get(msg.param_id)
            if index is None:  # PX4 stays silent on unknown names; the client times out
                return settings, []
            return settings, [param_value(settings, index)]
        case ParamSet():
            return _set(msg, settings)
    raise TypeError(f"not a parameter message: {type(msg).__name__}")


def _set(msg: ParamSet, settings: Settings) -> tuple[Settings, list[Message]]:
    index = BY_NAME.get(msg.param_id)
    if index is None:
        return settings, [StatusText(MAV_SEVERITY_WARNING, f"param {msg.param_id}: unknown")]
    p = PARAMS[index]
    reason = None
    new = settings
    if p.put is None:
        reason = "read-only"
    elif msg.param_type != p.param_type:
        reason = "wrong type"
    else:
        value = from_wire(msg.value, p.param_type)
        try:
            new = p.put(settings, value)
        except (ValueError, TypeError) as exc:
            reason = _short(str(exc))
    replies: list[Message] = [param_value(new, index)]
    if reason is not None:
        text = f"{p.name}: {reason}"
        replies.append(StatusText(MAV_SEVERITY_WARNING, text[:50]))
    return new, replies
