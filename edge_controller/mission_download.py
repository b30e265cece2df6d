"""`edgempc edge --mission from-vehicle`: the mission a ground station uploaded to the vehicle,
downloaded over MAVLink before the flight (MISSION_REQUEST_LIST, MISSION_REQUEST_INT for each
item, MISSION_ACK) and turned into the edge's waypoints mission in the model frame.

Where the vehicle's NED origin is on the globe comes from its HOME_POSITION (given both ways,
lat/lon/alt and NED). Only positional items become waypoints (NAV_WAYPOINT, and NAV_TAKEOFF's
height above its start); other commands are left to the vehicle. Deadlines are on
CLOCK_MONOTONIC; waiting is the endpoint's poll.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from edge_controller.missions import MissionConfig
from geometry import geodetic
from mavlink_bridge import messages as mm
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.frames import ned_to_model_vec
from mavlink_bridge.messages import (
    CommandLong,
    HomePosition,
    MissionAck,
    MissionCount,
    MissionItem,
    MissionRequest,
    MissionRequestList,
)

FROM_VEHICLE = "from-vehicle"
RETRY_S = 0.5  # an unanswered request is sent again this often (UDP may lose it)
WAYPOINT_COMMANDS = (mm.MAV_CMD_NAV_WAYPOINT, mm.MAV_CMD_NAV_TAKEOFF)


class DownloadError(ConnectionError):
    """No mission could be had from the vehicle (the message says why)."""


def _ask(ep: MavEndpoint, msg, match, deadline_ns: int, what: str):
    """Send `msg` (again every RETRY_S) until a reply `match(m)` accepts arrives."""
    while time.monotonic_ns() < deadline_ns:
        ep.send(msg)
        until = min(deadline_ns, time.monotonic_ns() + int(RETRY_S * 1e9))
        while time.monotonic_ns() < until:
            for inbound in ep.poll(0.05):
                if match(inbound.msg):
                    return inbound.msg
    raise DownloadError(f"mission download: no {what} from the vehicle")


def download(
    ep: MavEndpoint, target: tuple[int, int], timeout_s: float = 10.0
) -> tuple[list[MissionItem], HomePosition]:
    """The vehicle's mission items (INT form) and its home."""
    deadline = time.monotonic_ns() + int(timeout_s * 1e9)
    sysid, compid = target
    home = _ask(
        ep,
        CommandLong(mm.MAV_CMD_REQUEST_MESSAGE, (float(mm.MSG_ID_HOME_POSITION),) + (0.0,) * 6,
                    sysid, compid),
        lambda m: isinstance(m, HomePosition),
        deadline,
        "HOME_POSITION",
    )  # fmt: skip
    count = _ask(
        ep,
        MissionRequestList(mm.MAV_MISSION_TYPE_MISSION, sysid, compid),
        lambda m: isinstance(m, MissionCount) and m.mission_type == mm.MAV_MISSION_TYPE_MISSION,
        deadline,
        "MISSION_COUNT",
    )
    items = []
    for seq in range(count.count):
        items.append(
            _ask(
                ep,
                MissionRequest(seq, mm.MAV_MISSION_TYPE_MISSION, True, sysid, compid),
                lambda m, seq=seq: isinstance(m, MissionItem) and m.seq == seq,
                deadline,
                f"MISSION_ITEM_INT {seq}",
            )
        )
    ep.send(MissionAck(mm.MAV_MISSION_ACCEPTED, mm.MAV_MISSION_TYPE_MISSION, sysid, compid))
    return items, home


def waypoints_model(items: list[MissionItem], home: HomePosition) -> list[tuple[float, ...]]:
    """The positional items as waypoints in the model frame (NWU metres about the origin)."""
    origin = geodetic.origin_of(
        home.lat_e7 / 1e7, home.lon_e7 / 1e7, home.alt_mm / 1e3, home.pos_ned_m
    )
    home_ned = np.asarray(home.pos_ned_m, dtype=float)
    out = []
    for it in items:
        if it.command not in WAYPOINT_COMMANDS or not it.as_int:
            continue
        if it.frame not in (mm.MAV_FRAME_GLOBAL_INT, mm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            continue
        relative = it.frame == mm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        ned = geodetic.item_ned(int(it.x), int(it.y), it.z, relative, home_ned, origin)
        if it.command == mm.MAV_CMD_NAV_TAKEOFF:
            ned[:2] = home_ned[:2]  # straight up from home
        out.append(tuple(float(c) for c in ned_to_model_vec(ned)))
    return out


def mission_from_vehicle(
    template: MissionConfig, ep: MavEndpoint, target: tuple[int, int], timeout_s: float = 10.0
) -> MissionConfig:
    """The waypoints mission (`template`'s speed and 0.4 m acceptance) of the vehicle's mission."""
    items, home = download(ep, target, timeout_s)
    points = waypoints_model(items, home)
    if not points:
        raise DownloadError(
            f"mission download: the vehicle's mission has no waypoints ({len(items)} items)"
        )
    try:
        return dataclasses.replace(
            template, name=FROM_VEHICLE, kind="waypoints", waypoints_m=tuple(points)
        )
    except ValueError as exc:
        raise DownloadError(f"mission from the vehicle: {exc}") from None
