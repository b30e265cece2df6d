"""COMMAND_LONG / COMMAND_INT handling for the vehicle, PX4-style.

Every command addressed to us gets exactly one COMMAND_ACK: ACCEPTED, DENIED (a STATUSTEXT says
why) or UNSUPPORTED for every command id we do not implement, never silence, because clients such
as MAVSDK retransmit an unanswered command and then report a timeout instead of the reason.
Messages a command asks for (AUTOPILOT_VERSION, HOME_POSITION, ...) go out after its ACK.

Parameters: MAVLink lets a sender put NaN in a float parameter for "default / unchanged" (MAVSDK
does, e.g. NAV_TAKEOFF without an altitude), so NaN is allowed and each command reads it as its
default; an infinity is never meaningful and denies the command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from mavlink_bridge import messages as mm
from mavlink_bridge.messages import ARM_DISARM_FORCE_MAGIC, MavResult, Message
from vehicle_sim import px4
from vehicle_sim.px4 import Requested


@dataclass
class Outcome:
    result: MavResult
    reason: str = ""  # why it was denied, for STATUSTEXT
    then: list[Message] = field(default_factory=list)  # sent after the ACK


def accepted(*then: Message) -> Outcome:
    return Outcome(MavResult.ACCEPTED, then=list(then))


def denied(reason: str) -> Outcome:
    return Outcome(MavResult.DENIED, reason)


# Commands that only ask (for a message, the capabilities, home): anyone may, as on PX4. Every
# other command changes the vehicle and passes the sender policy for its group first
# (failsafe/senders.py's CommandAccess); a command not named here is in "modes".
READ_ONLY = frozenset(
    {
        mm.MAV_CMD_REQUEST_MESSAGE,
        mm.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        mm.MAV_CMD_GET_HOME_POSITION,
    }
)
GROUPS = {
    mm.MAV_CMD_COMPONENT_ARM_DISARM: "arming",
    mm.MAV_CMD_SET_MESSAGE_INTERVAL: "streams",
    mm.MAV_CMD_INJECT_FAILURE: "faults",
}
NAMES = {
    mm.MAV_CMD_COMPONENT_ARM_DISARM: "ARM_DISARM",
    mm.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    mm.MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF",
    mm.MAV_CMD_NAV_LAND: "NAV_LAND",
    mm.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
    mm.MAV_CMD_INJECT_FAILURE: "INJECT_FAILURE",
    mm.MAV_CMD_MISSION_START: "MISSION_START",
}


class CommandTarget(Protocol):
    """What a command can do to the vehicle (vehicle_sim/core.py's VehicleCore is one): the
    dispatch below needs nothing else of it, so it imports nothing of the core's."""

    armed: bool
    landed: bool

    def arm_disarm(self, arm: bool, force: bool, sender: tuple[int, int]) -> Outcome: ...
    def request(self, req: Requested, cause: str) -> Outcome: ...
    def takeoff(self, height_m: float | None) -> Outcome: ...
    def land(self) -> Outcome: ...
    def offboard(self) -> Outcome: ...
    def set_message_interval(self, msg_id: float, interval_us: float) -> Outcome: ...
    def inject_failure(self, unit: float, kind: float) -> Outcome: ...
    def start_mission(self) -> Outcome: ...
    def autopilot_version(self) -> Message: ...
    def home_position(self) -> Message: ...
    def heartbeat(self) -> Message: ...
    def stream_message(self, msg_id: int) -> Message | None: ...


def is_read_only(command: int) -> bool:
    return command in READ_ONLY


def command_group(command: int) -> str | None:
    """The sender policy's group of a command; None for a read, which anyone may send."""
    return None if command in READ_ONLY else GROUPS.get(command, "modes")


def command_name(command: int) -> str:
    return NAMES.get(command, f"command {command}")


def handle(
    v: CommandTarget, command: int, params: tuple[float, ...], sender: tuple[int, int]
) -> Outcome:
    """Carry out one command on the vehicle `v` (params: the seven float parameters) for
    `sender` (system id, component id), which the sender policy has already let through."""
    if any(math.isinf(p) for p in params):
        return denied("infinite parameter")
    match command:
        case mm.MAV_CMD_COMPONENT_ARM_DISARM:
            if math.isnan(params[0]):
                return denied("arm: param1 must be 0 or 1")
            return v.arm_disarm(params[0] >= 0.5, params[1] == ARM_DISARM_FORCE_MAGIC, sender)
        case mm.MAV_CMD_DO_SET_MODE:
            return _set_mode(v, params)
        case mm.MAV_CMD_NAV_TAKEOFF:
            return v.takeoff(None if math.isnan(params[6]) else params[6])
        case mm.MAV_CMD_NAV_LAND:
            return v.land()
        case mm.MAV_CMD_SET_MESSAGE_INTERVAL:
            return v.set_message_interval(params[0], params[1])
        case mm.MAV_CMD_MISSION_START:
            return v.start_mission()
        case mm.MAV_CMD_INJECT_FAILURE:
            return v.inject_failure(params[0], params[1])
        case mm.MAV_CMD_REQUEST_MESSAGE:
            return _request_message(v, params[0])
        case mm.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if params[0] != 1.0:
                return denied("capabilities: param1 must be 1")
            return accepted(v.autopilot_version())
        case mm.MAV_CMD_GET_HOME_POSITION:
            return accepted(v.home_position())
    return Outcome(MavResult.UNSUPPORTED)


def _request_message(v: CommandTarget, msg_id: float) -> Outcome:
    if math.isnan(msg_id):
        return denied("request: no message id")
    match int(msg_id):
        case mm.MSG_ID_AUTOPILOT_VERSION:
            return accepted(v.autopilot_version())
        case mm.MSG_ID_HOME_POSITION:
            return accepted(v.home_position())
        case mm.MSG_ID_HEARTBEAT:
            return accepted(v.heartbeat())
        case x:
            msg = v.stream_message(x)
            if msg is None:
                return denied(f"request: message {x} not available")
            return accepted(msg)


def _set_mode(v: CommandTarget, params: tuple[float, ...]) -> Outcome:
    mode = px4.parse_set_mode(params)
    if mode is None:
        return denied("set mode: not a PX4 custom mode")
    name = px4.NAMES.get(mode, f"custom mode {mode:#x}")
    if mode == px4.OFFBOARD:
        return v.offboard()
    if mode == px4.AUTO_LOITER:
        return v.request(Requested.LOITER, f"GCS: {name}")
    if mode == px4.AUTO_LAND:
        return v.land()
    if mode == px4.AUTO_MISSION:
        return v.start_mission()
    if mode == px4.AUTO_TAKEOFF:
        return v.takeoff(None)
    if mode == px4.POSCTL:
        if v.armed and not v.landed:
            return denied("POSCTL: no manual control in flight")
        return v.request(Requested.NONE, f"GCS: {name}")
    return denied(f"{name} not supported")
