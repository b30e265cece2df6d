"""Opening a zenoh session from a `BusConfig`, failing with `BusError` instead of hanging."""

from __future__ import annotations

import json
from importlib.metadata import version

import zenoh

from edgempc.bus_config import BusConfig


class BusError(RuntimeError):
    """The bus cannot be opened (nobody at a connect endpoint, a listen port taken...)."""


def zenoh_version() -> str:
    return version("eclipse-zenoh")


def _zenoh_config(cfg: BusConfig) -> zenoh.Config:
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip_scouting))
    if cfg.connect:
        # Without these zenoh.open succeeds and keeps dialling in the background: a typo in an
        # endpoint would look like a quiet bus instead of an error.
        zc.insert_json5("connect/timeout_ms", str(cfg.connect_timeout_ms))
        zc.insert_json5("connect/exit_on_failure", "true")
    return zc


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a zenoh session or raise BusError naming the endpoints (never hangs longer than
    `connect_timeout_ms`)."""
    try:
        return zenoh.open(_zenoh_config(cfg))
    except zenoh.ZError as exc:
        parts = []
        if cfg.connect:
            parts.append(f"connect {', '.join(cfg.connect)} (timeout {cfg.connect_timeout_ms} ms)")
        if cfg.listen:
            parts.append(f"listen {', '.join(cfg.listen)}")
        where = "; ".join(parts) or "multicast scouting"
        raise BusError(f"bus: cannot open a {cfg.mode} session on {where}: {exc}") from None
