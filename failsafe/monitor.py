"""The onboard failsafe as a pure decision function with an injected clock.

The vehicle loop calls `evaluate` every physics step with what it knows (time on its own clock,
whether a valid edge command arrived, how many invalid ones came in a row, the geofence, whether
it is on the ground); `evaluate` returns the mode to fly in and, when the mode changes, the
cause. No I/O, no clock reads: tests drive it with made-up times, one rule at a time, the way
PX4's commander failsafe tests do. Causes are built from the configured limits, never from a
second copy of the numbers.

    DISARMED -arm-> IDLE -valid command-> EDGE
    EDGE -(no valid command for link_timeout_s | max_invalid_streak invalid in a row |
           outside the geofence)-> HOLD            (on the ground: -> IDLE instead)
    EDGE -no valid command for link_timeout_s, a plan of the edge's covering now (ride-through
          on)-> RIDE_THROUGH: the vehicle flies the edge's last plan itself
    RIDE_THROUGH -(the plan ended | ride_through_max_s | invalid streak | geofence)-> HOLD
    RIDE_THROUGH -valid commands streamed for recover_s, as from HOLD-> EDGE (bumpless)
    HOLD -valid commands streamed for recover_s since the HOLD began (and since the last
           invalid one), inside the fence, the edge's command not leaving it within
           fence_lookahead_s-> EDGE (bumpless: the vehicle blends from the hold command to the
           edge's over handback_s)
    HOLD -held for hold_timeout_s-> LAND -touchdown-> LANDED -> disarmed by the vehicle

The hold timer does not restart on a flap: a HOLD that begins within flap_window_s of the last
hand-back goes on counting from where that HOLD stopped, so a vehicle that flaps between HOLD
and EDGE still lands once it has held for hold_timeout_s in all. An EDGE stint longer than that
(the edge kept the vehicle once it had it) starts the count afresh.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

from configs.loader import check_range
from failsafe.geofence import Geofence

# The start of the cause of a geofence HOLD (report.py tells a breach from a link fault by it).
GEOFENCE_CAUSE = "left the geofence"


class Mode(StrEnum):
    DISARMED = "DISARMED"  # motors off
    IDLE = "IDLE"  # armed on the ground, waiting for the edge's first command
    EDGE = "EDGE"  # edge commands applied
    RIDE_THROUGH = "RIDE_THROUGH"  # the edge went quiet: the vehicle flies the edge's last plan
    HOLD = "HOLD"  # onboard position hold: the edge went quiet or misbehaved
    LAND = "LAND"  # onboard landing after a hold that lasted too long
    LANDED = "LANDED"  # on the ground after an onboard landing; disarms next


@dataclass(frozen=True)
class FailsafeConfig:
    # EDGE -> HOLD after this long without a valid command. PX4 uses 1 s (COM_OF_LOSS_T) and
    # ArduPilot 3 s; ours can be tighter because the hold controller is on board.
    link_timeout_s: float = 0.25
    hold_timeout_s: float = 10.0  # HOLD -> LAND after holding this long
    recover_s: float = 0.5  # HOLD -> EDGE once valid commands have streamed this long
    recover_gap_s: float = 0.1  # a gap longer than this restarts the recover_s count
    handback_s: float = 0.3  # HOLD -> EDGE blend time from the hold command to the edge's
    max_invalid_streak: int = 10  # this many refused commands in a row -> HOLD
    max_command_age_s: float = 0.2  # a command whose state stamp is older is stale (refused)
    geofence_radius_m: float = 30.0  # horizontal distance from home; beyond it -> HOLD
    geofence_max_alt_m: float = 15.0  # height above home; above it -> HOLD
    # HOLD -> EDGE only if the edge's command, flown from here for this long, stays inside.
    fence_lookahead_s: float = 1.0
    # A HOLD this soon after a hand-back is the same HOLD again: its timer counts on.
    flap_window_s: float = 2.0
    # A quiet link is ridden through on the edge's last plan (failsafe/plan.py) for as long as
    # the plan lasts, at most this long, before HOLD; 0 = off (HOLD at once, as without plans).
    ride_through_max_s: float = 5.0
    # The span of the edge's plans of five points (fewer: as far as they go), points evenly
    # spaced: the message carries no per-point times, so both sides read this one value.
    plan_length_s: float = 2.0

    def __post_init__(self) -> None:
        check_range("link_timeout_s", self.link_timeout_s, 0.02, 10.0, "s")
        check_range("hold_timeout_s", self.hold_timeout_s, 0.5, 600.0, "s")
        check_range("recover_s", self.recover_s, 0.0, 10.0, "s")
        check_range("recover_gap_s", self.recover_gap_s, 0.01, 5.0, "s")
        check_range("handback_s", self.handback_s, 0.0, 5.0, "s")
        check_range("max_invalid_streak", self.max_invalid_streak, 1, 10_000)
        check_range("max_command_age_s", self.max_command_age_s, 0.01, 10.0, "s")
        check_range("geofence_radius_m", self.geofence_radius_m, 1.0, 10_000.0, "m")
        check_range("geofence_max_alt_m", self.geofence_max_alt_m, 0.5, 10_000.0, "m")
        check_range("fence_lookahead_s", self.fence_lookahead_s, 0.0, 10.0, "s")
        check_range("flap_window_s", self.flap_window_s, 0.0, 600.0, "s")
        check_range("ride_through_max_s", self.ride_through_max_s, 0.0, 60.0, "s")
        check_range("plan_length_s", self.plan_length_s, 0.1, 10.0, "s")

    @property
    def geofence(self) -> Geofence:
        return Geofence(self.geofence_radius_m, self.geofence_max_alt_m)


@dataclass(frozen=True)
class FailsafeState:
    mode: Mode = Mode.DISARMED
    since_s: float = 0.0  # vehicle time the current mode began
    last_cmd_s: float | None = None  # vehicle time of the last valid edge command
    stream_start_s: float | None = None  # start of the current unbroken valid command stream
    held_s: float = 0.0  # time held in the HOLDs this one flapped on from (see the module doc)
    last_invalid_s: float | None = None  # in HOLD: the last step an edge command was refused


@dataclass(frozen=True)
class Inputs:
    t_s: float  # vehicle clock (sim time), seconds
    armed: bool
    landed: bool
    cmd_arrived: bool = False  # a valid edge command arrived since the last call
    invalid_streak: int = 0  # commands refused in a row since the last valid one
    outside_geofence: bool = False
    # The edge's latest command, flown from here, leaves the fence within fence_lookahead_s.
    cmd_leaves_fence: bool = False
    # Vehicle time the latest valid plan of the edge's ends (None: no plan kept).
    plan_end_s: float | None = None


@dataclass(frozen=True)
class Transition:
    old: Mode
    new: Mode
    t_s: float
    cause: str


def evaluate(
    state: FailsafeState, inp: Inputs, cfg: FailsafeConfig
) -> tuple[FailsafeState, Transition | None]:
    """One decision step. Returns the new state and the transition taken, if any."""
    s = state
    if inp.cmd_arrived:
        gap_ok = s.last_cmd_s is not None and inp.t_s - s.last_cmd_s <= cfg.recover_gap_s
        s = replace(s, last_cmd_s=inp.t_s, stream_start_s=s.stream_start_s if gap_ok else inp.t_s)

    def go(new: Mode, cause: str) -> tuple[FailsafeState, Transition]:
        return replace(s, mode=new, since_s=inp.t_s), Transition(s.mode, new, inp.t_s, cause)

    if not inp.armed:
        return go(Mode.DISARMED, "disarmed") if s.mode is not Mode.DISARMED else (s, None)
    quiet_s = inp.t_s - s.last_cmd_s if s.last_cmd_s is not None else float("inf")
    match s.mode:
        case Mode.DISARMED:
            return go(Mode.IDLE, "armed")
        case Mode.IDLE:
            if inp.cmd_arrived:
                return go(Mode.EDGE, "edge commands arriving")
        case Mode.EDGE:
            cause = _edge_fault(inp, quiet_s, cfg)
            if cause is not None:
                if inp.landed:
                    return go(Mode.IDLE, f"{cause}, on the ground")
                if inp.t_s - s.since_s >= cfg.flap_window_s:  # not a flap: a fresh hold timer
                    s = replace(s, held_s=0.0)
                # Only a quiet link is ridden through: a misbehaving edge's plan is not flown.
                quiet_only = _edge_fault(inp, 0.0, cfg) is None
                if quiet_only and ride_through_left_s(inp.t_s, inp.t_s, inp.plan_end_s, cfg) > 0:
                    return go(Mode.RIDE_THROUGH, cause)
                return go(Mode.HOLD, cause)
        case Mode.RIDE_THROUGH:
            if inp.invalid_streak > 0:
                s = replace(s, last_invalid_s=inp.t_s)
            if _recovered(s, inp, quiet_s, cfg):
                s = replace(s, last_invalid_s=None)
                return go(Mode.EDGE, f"valid edge commands streamed for {cfg.recover_s} s")
            cause = _edge_fault(inp, 0.0, cfg)  # the link is quiet: that is why we are here
            if cause is not None:
                return go(Mode.HOLD, cause)
            left_s = ride_through_left_s(inp.t_s, s.since_s, inp.plan_end_s, cfg)
            if left_s <= 0.0:
                ended = inp.plan_end_s is None or inp.t_s >= inp.plan_end_s + cfg.link_timeout_s
                why = "plan ended" if ended else f"rode through for {cfg.ride_through_max_s} s"
                return go(Mode.HOLD, f"{why} without the edge")
        case Mode.HOLD:
            if inp.invalid_streak > 0:
                s = replace(s, last_invalid_s=inp.t_s)
            held_s = s.held_s + (inp.t_s - s.since_s)
            if _recovered(s, inp, quiet_s, cfg):
                s = replace(s, held_s=held_s, last_invalid_s=None)
                return go(Mode.EDGE, f"valid edge commands streamed for {cfg.recover_s} s")
            if held_s >= cfg.hold_timeout_s:
                return go(Mode.LAND, f"held for {cfg.hold_timeout_s} s without the edge")
        case Mode.LAND:
            if inp.landed:
                return go(Mode.LANDED, "touchdown")
        case Mode.LANDED:
            pass
    return s, None


def ride_through_left_s(
    t_s: float, since_s: float, plan_end_s: float | None, cfg: FailsafeConfig
) -> float:
    """How much longer a ride-through that began at since_s may last at t_s: to the plan's end,
    at most ride_through_max_s from its start (0 with ride-through off or no plan). The plan's
    end is held for link_timeout_s as an edge command is: the edge's next plan, after a
    blackout as long as the plan, comes a control period or so after the old one ended."""
    if plan_end_s is None or cfg.ride_through_max_s <= 0.0:
        return 0.0
    return min(plan_end_s + cfg.link_timeout_s, since_s + cfg.ride_through_max_s) - t_s


def _recovered(s: FailsafeState, inp: Inputs, quiet_s: float, cfg: FailsafeConfig) -> bool:
    """Out of HOLD or RIDE_THROUGH: recover_s of valid commands, counted from the latest of the
    stream's start, the mode's start and the last invalid command (a stream from before, or one
    with refusals in it, does not count); inside the fence, the command not leaving it."""
    since = max(s.since_s, s.last_invalid_s if s.last_invalid_s is not None else -1.0)
    streaming = (
        s.stream_start_s is not None
        and quiet_s <= cfg.recover_gap_s
        and inp.t_s - max(since, s.stream_start_s) >= cfg.recover_s
    )
    return (
        streaming
        and not inp.outside_geofence
        and not inp.cmd_leaves_fence
        and inp.invalid_streak == 0
    )


def _edge_fault(inp: Inputs, quiet_s: float, cfg: FailsafeConfig) -> str | None:
    """Why the edge must not fly the vehicle any more, or None."""
    if inp.outside_geofence:
        return (
            f"{GEOFENCE_CAUSE} ({cfg.geofence_radius_m} m radius, {cfg.geofence_max_alt_m} m high)"
        )
    if inp.invalid_streak >= cfg.max_invalid_streak:
        return f"{cfg.max_invalid_streak} invalid commands in a row"
    if quiet_s > cfg.link_timeout_s:
        return f"no valid edge command for {cfg.link_timeout_s} s"
    return None


def edge_steady(state: FailsafeState, t_s: float, invalid_streak: int, cfg: FailsafeConfig) -> bool:
    """True if, at vehicle time t_s, `evaluate` would keep this EDGE state exactly as it is when
    no command arrives, the streak of invalid ones is `invalid_streak`, the vehicle is armed,
    airborne and inside the fence: the step can be skipped (lockstep skips such steps; a
    property test holds this against `evaluate`). The same expressions as `_edge_fault`."""
    if state.mode is not Mode.EDGE or state.last_cmd_s is None:
        return False
    return invalid_streak < cfg.max_invalid_streak and not (
        t_s - state.last_cmd_s > cfg.link_timeout_s
    )


def edge_steady_until(
    state: FailsafeState, k: int, dt_s: float, invalid_streak: int, cfg: FailsafeConfig
) -> int:
    """The first tick from k on (tick j at time j * dt_s) at which `edge_steady` is False:
    time alone can only turn it False (the link timeout), so every tick before it is steady."""
    if not edge_steady(state, k * dt_s, invalid_streak, cfg):
        return k
    # Start just short of the timeout, where the test flips, then find the flip exactly.
    near = int((state.last_cmd_s + cfg.link_timeout_s) / dt_s) - 2
    if near > k and edge_steady(state, near * dt_s, invalid_streak, cfg):
        k = near
    while edge_steady(state, (k + 1) * dt_s, invalid_streak, cfg):
        k += 1
    return k + 1
