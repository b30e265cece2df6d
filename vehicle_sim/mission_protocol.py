"""The MAVLink mission protocol as PX4 speaks it, for the mission, fence and rally plans.

Download (anyone may, as on PX4): MISSION_REQUEST_LIST -> MISSION_COUNT (0 when empty), then
each MISSION_REQUEST_INT (or the deprecated float MISSION_REQUEST) -> its item. Upload (a write:
the sender policy decides first): MISSION_COUNT -> we ask for each item in turn with
MISSION_REQUEST_INT -> MISSION_ACK once the last one is in; an item out of turn is asked for
again, a bad one ends the upload with MISSION_ACK(error) and keeps the old plan. MISSION_CLEAR_ALL
empties a plan (255: all of them). Items are kept in the INT form (lat/lon * 1e7). Pure state and
functions; no I/O. Flying the mission on board is vehicle_sim/auto_mission.py's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from mavlink_bridge import messages as mm
from mavlink_bridge.messages import (
    Message,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionItem,
    MissionRequest,
    MissionRequestList,
    MissionSetCurrent,
)

PLAN_TYPES = (mm.MAV_MISSION_TYPE_MISSION, mm.MAV_MISSION_TYPE_FENCE, mm.MAV_MISSION_TYPE_RALLY)
MAX_ITEMS = 500  # per plan: a bigger MISSION_COUNT is answered NO_SPACE
# The float frames and their INT twins (the store keeps the INT form).
TO_INT_FRAME = {
    mm.MAV_FRAME_GLOBAL: mm.MAV_FRAME_GLOBAL_INT,
    mm.MAV_FRAME_GLOBAL_RELATIVE_ALT: mm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
}
TO_FLOAT_FRAME = {v: k for k, v in TO_INT_FRAME.items()}
FRAMES = {
    mm.MAV_FRAME_GLOBAL_INT,
    mm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mm.MAV_FRAME_MISSION,  # commands with no position (DO_*, RTL...)
}

MissionMessage = MissionRequestList | MissionRequest | MissionCount | MissionItem
MissionMessage = MissionMessage | MissionClearAll | MissionSetCurrent | MissionAck
WRITES = (MissionCount, MissionItem, MissionClearAll, MissionSetCurrent)


@dataclass
class Upload:
    mission_type: int
    count: int
    sender: tuple[int, int]
    items: list[MissionItem] = field(default_factory=list)


@dataclass
class MissionStore:
    plans: dict[int, tuple[MissionItem, ...]] = field(
        default_factory=lambda: {t: () for t in PLAN_TYPES}
    )
    upload: Upload | None = None
    current: int = 0  # the mission item flown next (MISSION_CURRENT.seq)
    version: int = 0  # bumped by every change of the mission plan

    @property
    def mission(self) -> tuple[MissionItem, ...]:
        return self.plans[mm.MAV_MISSION_TYPE_MISSION]


def is_write(msg: object) -> bool:
    return isinstance(msg, WRITES)


def _ack(result: int, mission_type: int, sender: tuple[int, int]) -> MissionAck:
    return MissionAck(result, mission_type, *sender)


def refused(msg: MissionMessage, sender: tuple[int, int]) -> list[Message]:
    """The answer to a write the sender policy refused: the plan is unchanged."""
    return [_ack(mm.MAV_MISSION_DENIED, getattr(msg, "mission_type", 0), sender)]


def normalised(item: MissionItem) -> MissionItem | int:
    """The item in the INT form the store keeps, or the MAV_MISSION_RESULT refusing it."""
    frame = item.frame if item.as_int else TO_INT_FRAME.get(item.frame, item.frame)
    if frame not in FRAMES:
        return mm.MAV_MISSION_UNSUPPORTED_FRAME
    x, y = item.x, item.y
    if not item.as_int and frame != mm.MAV_FRAME_MISSION:
        if not (math.isfinite(x) and math.isfinite(y)):
            return mm.MAV_MISSION_INVALID
        x, y = round(x * 1e7), round(y * 1e7)
    if frame != mm.MAV_FRAME_MISSION and (not math.isfinite(item.z) or abs(y) > 1_800_000_000):
        return mm.MAV_MISSION_INVALID
    if frame != mm.MAV_FRAME_MISSION and abs(x) > 900_000_000:
        return mm.MAV_MISSION_INVALID
    if any(math.isinf(p) for p in item.params):
        return mm.MAV_MISSION_INVALID
    return dataclasses.replace(
        item, frame=frame, x=int(x), y=int(y), as_int=True, target_system=0, target_component=0
    )


def as_reply(item: MissionItem, as_int: bool, sender: tuple[int, int], current: int) -> MissionItem:
    """A stored item as the requester asked for it (INT, or the float MISSION_ITEM)."""
    out = dataclasses.replace(
        item, current=int(item.seq == current), target_system=sender[0], target_component=sender[1]
    )
    if as_int:
        return out
    float_frame = TO_FLOAT_FRAME.get(item.frame, item.frame)
    scale = 1e-7 if item.frame in TO_FLOAT_FRAME else 1.0
    return dataclasses.replace(
        out, frame=float_frame, x=item.x * scale, y=item.y * scale, as_int=False
    )


def handle(store: MissionStore, msg: MissionMessage, sender: tuple[int, int]) -> list[Message]:
    """One mission message from `sender` (whom the sender policy let through for a write):
    the store changed in place, the replies returned."""
    match msg:
        case MissionRequestList():
            if msg.mission_type not in PLAN_TYPES:
                return [_ack(mm.MAV_MISSION_UNSUPPORTED, msg.mission_type, sender)]
            return [MissionCount(len(store.plans[msg.mission_type]), msg.mission_type, *sender)]
        case MissionRequest():
            if store.upload is not None and store.upload.sender == sender:
                return []  # a request is ours to send during an upload, not the client's
            plan = store.plans.get(msg.mission_type, ())
            if not 0 <= msg.seq < len(plan):
                return [_ack(mm.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type, sender)]
            return [as_reply(plan[msg.seq], msg.as_int, sender, store.current)]
        case MissionCount():
            return _start_upload(store, msg, sender)
        case MissionItem():
            return _upload_item(store, msg, sender)
        case MissionClearAll():
            types = (
                PLAN_TYPES if msg.mission_type == mm.MAV_MISSION_TYPE_ALL else (msg.mission_type,)
            )
            if not set(types) <= set(PLAN_TYPES):
                return [_ack(mm.MAV_MISSION_UNSUPPORTED, msg.mission_type, sender)]
            for t in types:
                _commit(store, t, ())
            store.upload = None
            return [_ack(mm.MAV_MISSION_ACCEPTED, msg.mission_type, sender)]
        case MissionSetCurrent():
            if not 0 <= msg.seq < len(store.mission):
                return [_ack(mm.MAV_MISSION_INVALID_SEQUENCE, 0, sender)]
            store.current = msg.seq
            return [mm.MissionCurrent(store.current, len(store.mission))]
        case MissionAck():
            return []  # the end of a download: nothing to do
    raise TypeError(f"not a mission message: {type(msg).__name__}")


def _commit(store: MissionStore, mission_type: int, items: tuple[MissionItem, ...]) -> None:
    store.plans[mission_type] = items
    if mission_type == mm.MAV_MISSION_TYPE_MISSION:
        store.current = 0
        store.version += 1


def _start_upload(store: MissionStore, msg: MissionCount, sender: tuple[int, int]) -> list:
    if msg.mission_type not in PLAN_TYPES:
        return [_ack(mm.MAV_MISSION_UNSUPPORTED, msg.mission_type, sender)]
    if msg.count > MAX_ITEMS:
        return [_ack(mm.MAV_MISSION_NO_SPACE, msg.mission_type, sender)]
    if msg.count == 0:
        _commit(store, msg.mission_type, ())
        store.upload = None
        return [_ack(mm.MAV_MISSION_ACCEPTED, msg.mission_type, sender)]
    store.upload = Upload(msg.mission_type, msg.count, sender)  # a new count restarts it
    return [MissionRequest(0, msg.mission_type, True, *sender)]


def _upload_item(store: MissionStore, msg: MissionItem, sender: tuple[int, int]) -> list:
    up = store.upload
    if up is None or up.sender != sender or up.mission_type != msg.mission_type:
        return []  # no upload of this sender's under way: PX4 ignores it
    expected = len(up.items)
    if msg.seq != expected:
        return [MissionRequest(expected, up.mission_type, True, *sender)]
    item = normalised(msg)
    if isinstance(item, int):
        store.upload = None
        return [_ack(item, up.mission_type, sender)]
    up.items.append(item)
    if len(up.items) < up.count:
        return [MissionRequest(len(up.items), up.mission_type, True, *sender)]
    _commit(store, up.mission_type, tuple(up.items))
    store.upload = None
    return [_ack(mm.MAV_MISSION_ACCEPTED, up.mission_type, sender)]
