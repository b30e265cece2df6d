"""How a sample travels on the bus: JSON bytes of its payload plus the bus fields.

Encoding of a telemetry sample: one JSON object (UTF-8, encoding "application/json") holding the
payload's own fields under the same names the edge's MCAP channel uses (topic `command` carries
what `/edge/command` carries, etc.; numpy arrays become lists, NaN is written as null as in the
run logs), plus these bus fields:

- `seq`: per topic, 1, 2, 3... assigned when `publish` is called, so a gap seen by a subscriber is
  a message lost anywhere, in our queue or on the network (`EdgeBus.dropped` is our share);
- `t_pub_wall_ns`: CLOCK_REALTIME when `publish` was called (same-host age and latency);
- `src`: who published ("edge" unless the EdgeBus was made with another `source`), which
  `edgempc record` uses to name the MCAP channel (`/edge/command`);
- `t_src_ns`: only when `publish` was given `publish_time_ns`: the source's own stamp, the one
  the process log uses as MCAP publish time (the edge's CLOCK_MONOTONIC).

A payload field whose name is one of these four is carried as `payload_<name>` (the MAVLink
`seq` in `/edge/command` arrives as `payload_seq`); `decode_sample` undoes this.
"""

from __future__ import annotations

import json
from typing import Any

from edgempc.json_out import nan_to_null

RESERVED = ("seq", "t_pub_wall_ns", "src", "t_src_ns")


def json_default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    if hasattr(obj, "__dataclass_fields__"):
        return {k: getattr(obj, k) for k in obj.__dataclass_fields__}
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def encode(payload: dict[str, Any], **bus_fields: Any) -> bytes:
    """Payload + bus fields as JSON bytes; payload keys that clash get the `payload_` prefix."""
    body = {(f"payload_{k}" if k in RESERVED else k): v for k, v in payload.items()}
    body.update({k: v for k, v in bus_fields.items() if v is not None})
    # NaN -> null, as in the run logs; allow_nan=False proves none is left.
    default = lambda obj: nan_to_null(json_default(obj))  # noqa: E731
    return json.dumps(nan_to_null(body), default=default, allow_nan=False).encode()


def decode_sample(data: bytes | str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(payload as the process log has it, bus fields) from one telemetry sample's bytes.
    Raises ValueError on anything that is not a JSON object."""
    obj = json.loads(data)
    if not isinstance(obj, dict):
        raise ValueError(f"bus sample must be a JSON object, got {type(obj).__name__}")
    bus = {k: obj.pop(k) for k in RESERVED if k in obj}
    payload = {
        (k[8:] if k.startswith("payload_") and k[8:] in RESERVED else k): v for k, v in obj.items()
    }
    return payload, bus
