"""A hot standby edge's decisions, with no clock, socket or bus: whether to keep following the
edge that flies the vehicle, take the flight over, fly it from the start, or stop; and the
flight it takes over (the mission and its origin on the vehicle's clock, from the events the
active edge published).

What the standby knows comes from the bus (edgempc/failover.py): which edges hold an "active"
liveliness token for the vehicle, the active edge's mission events (its start, the latest
switch, its end) and its latest command. Mission time is vehicle time minus the mission's
`t0_vehicle_s`, so a flight taken over resumes at the vehicle's current mission time with no
clock of the dead edge's needed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from configs.loader import from_dict
from edge_controller.missions import Mission, MissionConfig


@dataclass(frozen=True)
class Followed:
    """A snapshot of what the standby has heard of the active edge."""

    active: frozenset[str] = frozenset()  # edge ids holding the vehicle's "active" token
    seen_active: bool = False  # an active edge was seen at all (else: wait for one)
    start: dict | None = None  # its /edge/mission "start" event
    switch: dict | None = None  # its latest "switch" event (a mission from the bus)
    ended: dict | None = None  # its "end" event: it finished (or gave up) on its own
    last_u: tuple[float, ...] | None = None  # its latest command's model input


FOLLOW, TAKE_OVER, FLY_FROM_START, DONE = "follow", "take_over", "fly_from_start", "done"


def decide(f: Followed, own_id: str) -> str:
    """What the standby does now. An edge that ended on its own is not failed over: the
    flight is over (or the vehicle's own failsafe has it)."""
    if f.active - {own_id}:
        return FOLLOW
    if f.ended is not None:
        return DONE
    if not f.seen_active:
        return FOLLOW
    return FLY_FROM_START if f.start is None else TAKE_OVER


def flight_of(f: Followed, base: MissionConfig) -> tuple[Mission, float]:
    """The mission being flown and its t0 on the vehicle clock: the latest switch's, else the
    start's (whose mission is `base`, the one both edges were given)."""
    if f.switch is not None:
        cfg = from_dict(MissionConfig, f.switch["mission"], where="bus mission switch")
        return Mission(cfg, np.asarray(f.switch["start_m"])), float(f.switch["t0_vehicle_s"])
    s = f.start
    return Mission(base, np.asarray(s["start_m"]), cut_s=s.get("cut_s")), float(s["t0_vehicle_s"])


@dataclass
class TakeOver:
    """What EdgeNode.run needs to take a flight over: the mission and t0, the dead edge's
    mission events (to log as ours), its last input, and `yield_to()`: the id of an edge that
    is active again (the standby steps back while the vehicle has not taken it as its peer)."""

    mission: Mission
    t0_vehicle_s: float
    events: list[dict]
    last_u: tuple[float, ...] | None
    from_edges: frozenset[str]
    yield_to: Callable[[], str | None]
