"""AUTO.MISSION flown on board: the uploaded mission's items one by one with the vehicle's own
hold controller (failsafe/hold_controller.py), as PX4 flies a mission without an outside computer.

Positional items (NAV_WAYPOINT, NAV_TAKEOFF) are flown to their point in the local NED frame
(geometry/geodetic.py about the configured home; a *_RELATIVE_ALT frame's height is above home)
and are reached within param2 metres (DEFAULT_ACCEPTANCE_M when 0: the edge's waypoint
acceptance); NAV_LAND lands where it is, NAV_RETURN_TO_LAUNCH flies home at its height and
lands; other commands (DO_*) are passed over. Started on the ground, the vehicle first climbs
straight up to the first item's height. Each reached item gives MISSION_ITEM_REACHED and
MISSION_CURRENT; after the last one the vehicle loiters there (AUTO.LOITER), as PX4 does.
Time is the vehicle clock; positions NED metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from geometry import geodetic
from geometry.geodetic import Origin
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import Message, MissionCurrent, MissionItem, MissionItemReached
from vehicle_sim import dynamics
from vehicle_sim.commands import Outcome, denied
from vehicle_sim.mission_protocol import MissionStore
from vehicle_sim.px4 import Requested

DEFAULT_ACCEPTANCE_M = 0.4
CLIMB_DONE_M = 0.3  # the climb before the first item ends within this height of it
NAV = (
    mm.MAV_CMD_NAV_WAYPOINT,
    mm.MAV_CMD_NAV_TAKEOFF,
    mm.MAV_CMD_NAV_LAND,
    mm.MAV_CMD_NAV_RETURN_TO_LAUNCH,
)


@dataclass
class AutoMission:
    """Where the onboard mission is: the item flown, and the point it flies to."""

    index: int
    climbing: bool  # started on the ground: straight up first
    item_start_ned: np.ndarray  # where the vehicle was when the item became current
    target_ned: np.ndarray
    returning: bool = False  # NAV_RETURN_TO_LAUNCH: flying home, then it lands


class MissionHost(Protocol):
    state: np.ndarray
    armed: bool
    landed: bool
    home_ned: np.ndarray
    origin: Origin
    missions: MissionStore
    auto: AutoMission | None

    def request(self, req: Requested, cause: str) -> Outcome: ...
    def land(self) -> Outcome: ...
    def status(self, text: str) -> None: ...


def item_ned(item: MissionItem, home_ned: np.ndarray, origin: Origin) -> np.ndarray:
    relative = item.frame == mm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    return geodetic.item_ned(int(item.x), int(item.y), item.z, relative, home_ned, origin)


def acceptance_m(item: MissionItem) -> float:
    r = item.params[1]
    return r if math.isfinite(r) and r > 0 else DEFAULT_ACCEPTANCE_M


def _first_nav(items: tuple[MissionItem, ...], start: int) -> int | None:
    return next((i for i in range(start, len(items)) if items[i].command in NAV), None)


def start(v: MissionHost) -> Outcome:
    """DO_SET_MODE AUTO.MISSION / MISSION_START: fly the mission from its current item."""
    if not v.armed:
        return denied("mission: disarmed")
    items = v.missions.mission
    first = _first_nav(items, v.missions.current)
    if first is None:
        return denied("mission: no mission uploaded")
    here = v.state[dynamics.POS].copy()
    v.auto = AutoMission(first, v.landed, here, here)
    out = v.request(Requested.MISSION, "GCS: AUTO.MISSION")
    if out.result is not mm.MavResult.ACCEPTED:
        v.auto = None
        return out
    _set_target(v, items[first])
    return out


def _set_target(v: MissionHost, item: MissionItem) -> None:
    a = v.auto
    assert a is not None
    here = v.state[dynamics.POS]
    if item.command == mm.MAV_CMD_NAV_TAKEOFF:
        target = item_ned(item, v.home_ned, v.origin)
        target[:2] = a.item_start_ned[:2]  # straight up from where it began
    elif item.command == mm.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        target = np.array([v.home_ned[0], v.home_ned[1], here[2]])
    elif item.command == mm.MAV_CMD_NAV_WAYPOINT:
        target = item_ned(item, v.home_ned, v.origin)
    else:  # NAV_LAND: where it is
        target = here.copy()
    if a.climbing:
        target = np.array([a.item_start_ned[0], a.item_start_ned[1], target[2]])
    a.target_ned = target


def target(v: MissionHost) -> np.ndarray:
    """Where the hold controller flies to now."""
    return v.auto.target_ned if v.auto is not None else v.state[dynamics.POS].copy()


def advance(v: MissionHost) -> list[Message]:
    """Once per physics step in AUTO.MISSION: the item reached, the next one begun."""
    a, store = v.auto, v.missions
    if a is None:
        return []
    items, pos = store.mission, v.state[dynamics.POS]
    if a.index >= len(items):
        return []
    item = items[a.index]
    if a.climbing:
        if abs(pos[2] - a.target_ned[2]) < CLIMB_DONE_M:
            a.climbing = False
            _set_target(v, item)
        return []
    if item.command == mm.MAV_CMD_NAV_LAND:
        v.auto = None
        v.land()
        return [MissionItemReached(a.index)]
    if np.linalg.norm(pos - a.target_ned) >= acceptance_m(item):
        return []
    out: list[Message] = [MissionItemReached(a.index)]
    if item.command == mm.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        v.auto = None
        v.land()
        return out
    nxt = _first_nav(items, a.index + 1)
    if nxt is None:  # done: loiter at the last point
        store.current = len(items) - 1
        reached = a.target_ned.copy()
        v.auto = None
        v.request(Requested.LOITER, "mission finished")
        v.modes.hold_pos_ned = reached  # type: ignore[attr-defined]
        v.status("Mission finished, loitering")
        return [*out, MissionCurrent(store.current, len(items))]
    store.current = nxt
    a.index, a.item_start_ned = nxt, pos.copy()
    _set_target(v, items[nxt])
    return [*out, MissionCurrent(store.current, len(items))]
