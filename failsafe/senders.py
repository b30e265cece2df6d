"""Who may change what the vehicle does: one sender policy for every command it accepts.

Setpoints, arming and disarming, mode changes, take-off and landing, stream rates and parameter
writes all pass through `refusal`; reads (parameters, requested messages, clock sync) do not,
as on PX4, where any ground station may look. Senders are (system id, component id) pairs,
component 0 meaning any component of that system. Without signing the ids are only claims
(anyone on the network can put 255/191 in a header): signing is what makes them proof, so when
it is on, whatever changes the vehicle must also have come signed.
"""

from __future__ import annotations

from dataclasses import dataclass

Sender = tuple[int, int]


def listed(sysid: int, compid: int, senders: tuple[Sender, ...]) -> bool:
    return any(sysid == s and c in (0, compid) for s, c in senders)


@dataclass(frozen=True)
class SenderPolicy:
    senders: tuple[Sender, ...]  # who may command the vehicle
    signing: bool = False  # MAVLink 2 signing is on: commands must come signed

    def refusal(self, sysid: int, compid: int, signed: bool) -> str | None:
        """Why a command from this sender must be refused ("unknown_sender", "unsigned")."""
        if not listed(sysid, compid, self.senders):
            return "unknown_sender"
        if self.signing and not signed:
            return "unsigned"
        return None
