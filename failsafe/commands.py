"""Which attitude commands the vehicle may fly: the validity and command-age rules, beside the
geofence and sender rules. Plain numbers in, a reason out: no transport types, so the onboard
failsafe depends on nothing of the edge's.

A command is refused whole, never half-applied: one that ignores attitude or throttle, asks for
a body thrust vector, or carries a non-finite number. Its age is judged only for senders that
stamp it with the vehicle's own clock (the state it was computed from).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# SET_ATTITUDE_TARGET type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK: set = "ignore").
THRUST_BODY_SET = 32
THROTTLE_IGNORE = 64
ATTITUDE_IGNORE = 128
# A command stamped this far ahead of the arrival time was computed from a state the vehicle
# has not produced yet (allows for rounding of millisecond stamps).
MAX_FUTURE_S = 0.05


@dataclass(frozen=True)
class AttitudeCommand:
    """What the rules read from a SET_ATTITUDE_TARGET."""

    target_system: int
    target_component: int
    type_mask: int
    q_ned: tuple[float, ...]
    thrust_norm: float
    stamp_s: float  # time_boot_ms / 1000: the sender's clock (the vehicle's, for our edge)


def attitude_refusal(cmd: AttitudeCommand, system_id: int, component_id: int) -> str | None:
    """Why this command must not be applied, or None if it may."""
    if cmd.target_system not in (0, system_id) or cmd.target_component not in (0, component_id):
        return "wrong_target"
    mask = cmd.type_mask & 0xFF
    if mask & ATTITUDE_IGNORE:
        return "attitude_ignored"
    if mask & THROTTLE_IGNORE:
        return "throttle_ignored"
    if mask & THRUST_BODY_SET:
        return "thrust_body_unsupported"
    if not all(math.isfinite(c) for c in (*cmd.q_ned, cmd.thrust_norm)):
        return "non_finite"
    norm = math.sqrt(sum(c * c for c in cmd.q_ned))
    if not 0.9 <= norm <= 1.1:
        return "quaternion_not_unit"
    if not 0.0 <= cmd.thrust_norm <= 1.0:
        return "thrust_out_of_range"
    return None


def age_refusal(stamp_s: float, t_rx_s: float, max_age_s: float) -> str | None:
    """A command stamped on the vehicle clock at `stamp_s`, arriving at `t_rx_s` (vehicle
    clock): "stale" if older than `max_age_s`, "future_stamp" if from a state not yet made."""
    age_s = t_rx_s - stamp_s
    if age_s > max_age_s:
        return "stale"
    if age_s < -MAX_FUTURE_S:
        return "future_stamp"
    return None


def unit_quaternion(q: tuple[float, ...]) -> tuple[float, ...]:
    norm = math.sqrt(sum(c * c for c in q))
    return tuple(c / norm for c in q)
