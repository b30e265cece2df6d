"""The transfer protocols' messages (missions, fence and rally points; parameters) and their
constants, as our dataclasses: part of mavlink_bridge/messages.py, which re-exports them."""

from __future__ import annotations

from dataclasses import dataclass

MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_FRAME_GLOBAL_INT = 5
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6

MAV_MISSION_TYPE_MISSION = 0
MAV_MISSION_TYPE_FENCE = 1
MAV_MISSION_TYPE_RALLY = 2
MAV_MISSION_TYPE_ALL = 255
MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_UNSUPPORTED_FRAME = 2
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_NO_SPACE = 4
MAV_MISSION_INVALID = 5
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_DENIED = 14
MAV_MISSION_OPERATION_CANCELLED = 15


@dataclass(frozen=True)
class MissionRequestList:
    mission_type: int = 0
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class MissionCount:
    count: int
    mission_type: int = 0
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True)
class MissionRequest:
    """MISSION_REQUEST_INT (as_int) or the deprecated float MISSION_REQUEST."""

    seq: int
    mission_type: int = 0
    as_int: bool = True
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True)
class MissionItem:
    """MISSION_ITEM_INT (as_int: x/y are lat/lon * 1e7 in a *_INT frame) or the float
    MISSION_ITEM (x/y degrees). The mission store keeps the INT form."""

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float] = (0.0,) * 4
    x: float = 0
    y: float = 0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1
    mission_type: int = 0
    as_int: bool = True
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True)
class MissionAck:
    type: int  # MAV_MISSION_RESULT
    mission_type: int = 0
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True)
class MissionClearAll:
    mission_type: int = 0
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class MissionSetCurrent:
    seq: int
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class MissionCurrent:
    seq: int
    total: int = 0


@dataclass(frozen=True)
class MissionItemReached:
    seq: int


@dataclass(frozen=True)
class ParamRequestList:
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class ParamRequestRead:
    param_id: str  # used when param_index is -1
    param_index: int = -1
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class ParamSet:
    param_id: str
    value: float  # as on the wire: an INT32 parameter's bits packed into the float (PX4)
    param_type: int
    target_system: int = 1
    target_component: int = 1


@dataclass(frozen=True)
class ParamValue:
    param_id: str
    value: float  # as on the wire (see ParamSet)
    param_type: int
    param_count: int
    param_index: int
