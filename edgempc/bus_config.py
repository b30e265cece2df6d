"""The bus's settings: `BusConfig` (one zenoh session), loaded from configs/bus.toml, the
tool-side variant (watch, record, a mission sender) and the key-chunk rule for vehicle ids."""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from configs.loader import CONFIG_DIR, ConfigError, check_range, load

BUS_CONFIG_PATH = CONFIG_DIR / "bus.toml"
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class BusConfig:
    """Settings of one zenoh session. `fly` leaves the bus off unless `enabled`."""

    enabled: bool = False
    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)  # zenoh endpoints
    connect: tuple[str, ...] = ()
    # Multicast scouting finds peers on a LAN without endpoints, but it floods every interface
    # and fails on hosts without multicast; off by default, endpoints are explicit.
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    connect_timeout_ms: int = 2000  # opening fails (BusError) if a connect endpoint is silent
    key_prefix: str = "edgempc"
    queue_size: int = 4096  # publish queue; a full queue drops (counted) rather than block
    # "block": the sender thread waits when the network is congested (our queue then fills and
    # drops, counted); "drop": zenoh drops silently and only the subscriber's seq gaps show it.
    congestion_control: Literal["block", "drop"] = "block"

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, got {self.mode!r}")
        for name in ("listen", "connect"):
            for i, ep in enumerate(getattr(self, name)):
                _check_endpoint(f"{name}[{i}]", ep)
        for name in ("connect_timeout_ms", "queue_size"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise ValueError(f"{name} must be an integer, got {getattr(self, name)!r}")
        check_range("connect_timeout_ms", self.connect_timeout_ms, 50, 600_000, "ms")
        check_range("queue_size", self.queue_size, 1, 10_000_000)
        if not all(_KEY_CHUNK.match(c) for c in self.key_prefix.split("/")):
            raise ValueError(
                f"key_prefix must be plain key chunks (letters, digits, _ . -) joined by '/', "
                f"got {self.key_prefix!r}"
            )
        if self.congestion_control not in ("block", "drop"):
            raise ValueError(
                f"congestion_control must be block or drop, got {self.congestion_control!r}"
            )
        if self.mode == "client" and not self.connect:
            raise ValueError("mode 'client' needs at least one connect endpoint")
        if not (self.listen or self.connect or self.multicast_scouting):
            raise ValueError(
                "no listen or connect endpoint and multicast_scouting off: this session could "
                "reach nobody"
            )

    def for_tool(self, connect: tuple[str, ...] | None = None) -> BusConfig:
        """The settings a tool (watch, record, a mission sender) uses to reach the edge: it
        connects to `connect` or else to the endpoints the edge listens on, and listens on none
        (so it never takes the edge's port)."""
        if connect is None:
            connect = self.connect or tuple(_reachable(ep) for ep in self.listen)
        return BusConfig(
            enabled=True,
            mode="peer" if self.mode == "router" else self.mode,
            listen=(),
            connect=tuple(connect),
            multicast_scouting=self.multicast_scouting,
            gossip_scouting=self.gossip_scouting,
            connect_timeout_ms=self.connect_timeout_ms,
            key_prefix=self.key_prefix,
            queue_size=self.queue_size,
            congestion_control=self.congestion_control,
        )


def _check_endpoint(name: str, ep: Any) -> None:
    if not isinstance(ep, str) or not _ENDPOINT.match(ep):
        raise ValueError(f"{name} must be a zenoh endpoint like 'tcp/127.0.0.1:7447', got {ep!r}")
    proto, _, addr = ep.partition("/")
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        host, sep, port = addr.split("#")[0].rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"{name} must be {proto}/HOST:PORT with PORT 0..65535, got {ep!r}")


def _reachable(listen_ep: str) -> str:
    """A listen endpoint as a peer would dial it (a wildcard address becomes loopback)."""
    return listen_ep.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def load_bus_config(path: str | Path | None = None) -> BusConfig:
    return load(BusConfig, path or BUS_CONFIG_PATH)


def add_tool_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by the bus tools (watch, record)."""
    p.add_argument("--bus-config", help="bus TOML (default configs/bus.toml)")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint to dial, e.g. tcp/127.0.0.1:7447 (repeatable; default: the "
        "endpoints the edge listens on in the bus config)",
    )
    p.add_argument("--vehicle", default="*", help="vehicle id, or * for all (default)")


def tool_config(args: argparse.Namespace) -> BusConfig:
    """The tool-side BusConfig from `add_tool_arguments` options (ConfigError if invalid)."""
    base = load_bus_config(args.bus_config)
    try:
        return base.for_tool(tuple(args.connect) if args.connect else None)
    except ValueError as exc:
        raise ConfigError(f"--connect: {exc}") from None


def check_vehicle_id(vehicle_id: str) -> None:
    if not isinstance(vehicle_id, str) or not _KEY_CHUNK.match(vehicle_id):
        raise ValueError(
            f"vehicle_id must be one key chunk (letters, digits, _ . -), got {vehicle_id!r}"
        )
