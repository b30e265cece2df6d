"""JSON schemas for the log channels that have a Foxglove well-known equivalent.

Foxglove reads JSON-encoded channels whose schema is named after one of its well-known types
(here foxglove.PoseInFrame), so these poses show up in its 3-D panel without conversion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}

POSE_IN_FRAME = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
    },
}


def pose_in_frame(
    t_s: float, frame_id: str, position: Sequence[float], q_wxyz: Sequence[float]
) -> dict:
    sec = math.floor(t_s)
    return {
        "timestamp": {"sec": int(sec), "nsec": int(round((t_s - sec) * 1e9)) % 1_000_000_000},
        "frame_id": frame_id,
        "pose": {
            "position": dict(zip("xyz", map(float, position), strict=True)),
            "orientation": {
                "x": float(q_wxyz[1]),
                "y": float(q_wxyz[2]),
                "z": float(q_wxyz[3]),
                "w": float(q_wxyz[0]),
            },
        },
    }


FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}
# The frame tree both logs carry, so that Foxglove's 3-D panel shows the edge's poses ("model":
# north-west-up, the paper's) and the vehicle's ("ned") together: "world" is the model frame's
# orientation at the NED origin (z up, as the panel draws), "model" coincides with it, and "ned"
# is it turned by pi about north (mavlink_bridge/frames.py: C = diag(1, -1, -1) = Rx(pi)).
WORLD_FRAME = "world"
FRAME_TREE = (
    ("world", "model", (1.0, 0.0, 0.0, 0.0)),  # (parent, child, q_wxyz of child in parent)
    ("world", "ned", (0.0, 1.0, 0.0, 0.0)),
)


def frame_transforms(t_s: float) -> list[dict]:
    """The FRAME_TREE as foxglove.FrameTransform messages stamped t_s (the log's clock)."""
    out = []
    for parent, child, q in FRAME_TREE:
        stamp = pose_in_frame(t_s, parent, (0.0, 0.0, 0.0), q)
        out.append(
            {
                "timestamp": stamp["timestamp"],
                "parent_frame_id": parent,
                "child_frame_id": child,
                "translation": stamp["pose"]["position"],
                "rotation": stamp["pose"]["orientation"],
            }
        )
    return out
