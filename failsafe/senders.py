"""Who may change what the vehicle does: one sender policy for every command it accepts.

What a sender may do is one setting, `CommandAccess`: for each group of commands (setpoints,
arming, modes, parameters, missions, stream rates, fault injection) who may send it:
"listed" (the vehicle's command_senders), "edge" (its vehicle_clock_senders: the edge alone),
"any" (anyone, as a bare PX4 does), or "none". The default is PX4's behaviour for the ground
stations it knows: every listed ground station (MAVSDK, QGroundControl, MAVProxy) and the edge
may arm, switch modes, take off and land, fly offboard setpoints, write parameters and missions.
Reads (parameters, missions, requested messages, clock sync) pass no policy, as on PX4, where any
ground station may look. Senders are (system id, component id) pairs, component 0 meaning any
component of that system. Without signing the ids are only claims (anyone on the network can put
255/191 in a header): signing is what makes them proof, so when it is on, whatever changes the
vehicle must also have come signed, whatever the group's access.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Literal

Sender = tuple[int, int]
Access = Literal["listed", "edge", "any", "none"]
ACCESS = ("listed", "edge", "any", "none")
GROUPS = ("setpoints", "arming", "modes", "parameters", "missions", "streams", "faults")


def listed(sysid: int, compid: int, senders: tuple[Sender, ...]) -> bool:
    return any(sysid == s and c in (0, compid) for s, c in senders)


@dataclass(frozen=True)
class CommandAccess:
    """Who may send each group of commands (see the module docstring)."""

    setpoints: Access = "listed"  # SET_ATTITUDE_TARGET
    arming: Access = "listed"  # COMPONENT_ARM_DISARM
    modes: Access = "listed"  # DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, MISSION_START, others
    parameters: Access = "listed"  # PARAM_SET
    missions: Access = "listed"  # mission, fence and rally upload, clear, set current
    streams: Access = "listed"  # SET_MESSAGE_INTERVAL
    faults: Access = "listed"  # INJECT_FAILURE (PX4 SITL's sensor failures)

    def __post_init__(self) -> None:
        for f in fields(self):
            if getattr(self, f.name) not in ACCESS:
                raise ValueError(f"command_access.{f.name} must be one of {', '.join(ACCESS)}")


@dataclass(frozen=True)
class SenderPolicy:
    senders: tuple[Sender, ...]  # who may command the vehicle ("listed")
    signing: bool = False  # MAVLink 2 signing is on: commands must come signed
    edge: tuple[Sender, ...] = ()  # the edge's ids ("edge")
    access: CommandAccess = field(default_factory=CommandAccess)

    def refusal(
        self, sysid: int, compid: int, signed: bool, group: str = "setpoints"
    ) -> str | None:
        """Why a command of `group` from this sender must be refused ("unknown_sender",
        "not_allowed", "unsigned"), or None."""
        who = getattr(self.access, group)
        if who == "none":
            return "not_allowed"
        if who == "edge" and not listed(sysid, compid, self.edge):
            return "not_allowed" if listed(sysid, compid, self.senders) else "unknown_sender"
        if who == "listed" and not listed(sysid, compid, self.senders):
            return "unknown_sender"
        if self.signing and not signed:
            return "unsigned"
        return None
