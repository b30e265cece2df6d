"""The onboard link-loss monitor as a pure decision function with an injected clock.

The vehicle loop calls `evaluate` every physics step with what it knows (time on its own clock,
when the last valid edge command arrived, whether it is on the ground); `evaluate` returns the
mode to fly in and, when the mode changes, the reason. No I/O, no clock reads: tests drive it with
made-up times. Reasons are built from the configured limits, never from a second copy of them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

from configs.loader import check_range


class Mode(StrEnum):
    DISARMED = "DISARMED"  # motors off
    IDLE = "IDLE"  # armed on the ground, waiting for the edge's first command
    EDGE = "EDGE"  # edge commands applied
    HOLD = "HOLD"  # onboard position hold: the edge went quiet
    LAND = "LAND"  # onboard landing after a hold that lasted too long
    LANDED = "LANDED"  # on the ground after an onboard landing; disarms next


@dataclass(frozen=True)
class FailsafeConfig:
    link_timeout_s: float = 0.25  # EDGE -> HOLD after this long without a valid command
    hold_timeout_s: float = 10.0  # HOLD -> LAND after holding this long
    recover_s: float = 0.5  # HOLD -> EDGE once valid commands have streamed this long
    recover_gap_s: float = 0.1  # a gap longer than this restarts the recover_s count

    def __post_init__(self) -> None:
        check_range("link_timeout_s", self.link_timeout_s, 0.02, 10.0, "s")
        check_range("hold_timeout_s", self.hold_timeout_s, 0.5, 600.0, "s")
        check_range("recover_s", self.recover_s, 0.0, 10.0, "s")
        check_range("recover_gap_s", self.recover_gap_s, 0.01, 5.0, "s")


@dataclass(frozen=True)
class FailsafeState:
    mode: Mode = Mode.DISARMED
    since_s: float = 0.0  # vehicle time the current mode began
    last_cmd_s: float | None = None  # vehicle time of the last valid edge command
    stream_start_s: float | None = None  # start of the current unbroken command stream


@dataclass(frozen=True)
class Inputs:
    t_s: float  # vehicle clock (sim time), seconds
    armed: bool
    landed: bool
    cmd_arrived: bool  # a valid edge command arrived since the last call


@dataclass(frozen=True)
class Transition:
    old: Mode
    new: Mode
    t_s: float
    reason: str


def evaluate(
    state: FailsafeState, inp: Inputs, cfg: FailsafeConfig
) -> tuple[FailsafeState, Transition | None]:
    """One decision step. Returns the new state and the transition taken, if any."""
    s = state
    if inp.cmd_arrived:
        gap_ok = s.last_cmd_s is not None and inp.t_s - s.last_cmd_s <= cfg.recover_gap_s
        s = replace(s, last_cmd_s=inp.t_s, stream_start_s=s.stream_start_s if gap_ok else inp.t_s)

    def go(new: Mode, reason: str) -> tuple[FailsafeState, Transition]:
        return replace(s, mode=new, since_s=inp.t_s), Transition(s.mode, new, inp.t_s, reason)

    if not inp.armed:
        if s.mode is not Mode.DISARMED:
            return go(Mode.DISARMED, "disarmed")
        return s, None
    quiet_s = inp.t_s - s.last_cmd_s if s.last_cmd_s is not None else float("inf")
    match s.mode:
        case Mode.DISARMED:
            return go(Mode.IDLE, "armed")
        case Mode.IDLE:
            if inp.cmd_arrived:
                return go(Mode.EDGE, "edge commands arriving")
        case Mode.EDGE:
            if quiet_s > cfg.link_timeout_s:
                if inp.landed:
                    return go(
                        Mode.IDLE, f"no edge command for {cfg.link_timeout_s} s on the ground"
                    )
                return go(Mode.HOLD, f"no valid edge command for {cfg.link_timeout_s} s")
        case Mode.HOLD:
            streaming = (
                s.stream_start_s is not None
                and quiet_s <= cfg.recover_gap_s
                and inp.t_s - s.stream_start_s >= cfg.recover_s
            )
            if streaming:
                return go(Mode.EDGE, f"edge commands streamed for {cfg.recover_s} s")
            if inp.t_s - s.since_s >= cfg.hold_timeout_s:
                return go(Mode.LAND, f"held for {cfg.hold_timeout_s} s without the edge")
        case Mode.LAND:
            if inp.landed:
                return go(Mode.LANDED, "touchdown")
        case Mode.LANDED:
            pass
    return s, None
