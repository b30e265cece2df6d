"""The asking side of the bus: `get` a vehicle's status or offer it a mission, and wait for the
edge's answer (`EdgeBus` in `edgempc.bus` answers)."""

from __future__ import annotations

import json
from typing import Any

import zenoh

from edgempc.bus_encoding import decode_sample, json_default
from edgempc.bus_session import BusError
from edgempc.json_out import dumps_bytes


def request(
    session: zenoh.Session,
    key: str,
    payload: dict[str, Any] | None = None,
    timeout_s: float = 2.0,
) -> list[dict[str, Any]]:
    """`get` on `key` (optionally with a JSON payload); the JSON replies, errors as
    {"error": text}. An empty list means no queryable answered within `timeout_s`."""
    body = None if payload is None else dumps_bytes(payload, default=json_default)
    out = []
    for reply in session.get(key, payload=body, timeout=timeout_s):
        if reply.ok is not None:
            out.append(json.loads(reply.ok.payload.to_bytes()))
        else:
            out.append({"error": reply.err.payload.to_string()})
    return out


def send_mission(
    session: zenoh.Session,
    vehicle_id: str,
    mission: dict[str, Any],
    key_prefix: str = "edgempc",
    timeout_s: float = 2.0,
) -> dict[str, Any]:
    """Offer a mission (TOML-equivalent dict) to one vehicle; its verdict. Raises BusError when
    no edge answers."""
    replies = request(session, f"{key_prefix}/{vehicle_id}/mission", mission, timeout_s)
    if not replies:
        raise BusError(f"bus: no edge answered on {key_prefix}/{vehicle_id}/mission")
    return replies[0]


def query_status(
    session: zenoh.Session, vehicle_id: str, key_prefix: str = "edgempc", timeout_s: float = 2.0
) -> dict[str, Any]:
    replies = request(session, f"{key_prefix}/{vehicle_id}/status", None, timeout_s)
    if not replies:
        raise BusError(f"bus: no edge answered on {key_prefix}/{vehicle_id}/status")
    return decode_sample(json.dumps(replies[0]))[0]
