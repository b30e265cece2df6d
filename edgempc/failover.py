"""Edge fail-over over the bus: which edge flies a vehicle, and a hot standby that follows it.

Every edge that flies a vehicle holds a Zenoh liveliness token `<prefix>/<vehicle>/edge/active/
<edge id>`; a standby holds `.../edge/standby/<edge id>`. A token vanishes when its session
does: a killed process's TCP connection to the router closes at once, so the standby hears of
a dead primary within milliseconds, with no heartbeat timeout of ours.

The standby (`edgempc edge --standby --edge-id ID`) opens its link and warms its solver, then
follows the active edge: its mission events (start, switch, end) and its latest command. It
sends the vehicle nothing while an active token is held (edge_controller/standby.py decides).
When the active edge's token goes, it declares its own and flies the flight on from where the
vehicle is (EdgeNode.run with a TakeOver). The vehicle (udpin) talks to one peer: the standby
is taken only once the dead edge was silent for the vehicle's `peer_silence_s`; until then its
datagrams are dropped. While it waits, an edge that is active again makes it step back.

An edge started without --standby first asks the bus whether another edge flies its vehicle,
and if one does, stands by instead of fighting it: a primary that comes back follows.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from configs.loader import ConfigError
from edge_controller.standby import (
    DONE,
    FLY_FROM_START,
    FOLLOW,
    Followed,
    TakeOver,
    decide,
    flight_of,
)
from edgempc.bus_config import BusConfig, check_vehicle_id
from edgempc.exit_codes import EXIT_FLIGHT

ACTIVE, STANDBY = "edge/active", "edge/standby"


def add_edge_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--standby",
        action="store_true",
        help="hot standby: follow the edge that flies this vehicle over the bus (a router), "
        "send nothing while it lives, take the flight over when it dies",
    )
    p.add_argument(
        "--edge-id",
        type=_edge_id,
        help="this edge's name on the bus (default 'edge'); its log is then edge-ID.mcap",
    )
    p.add_argument(
        "--link-id",
        type=_link_id,
        help="MAVLink signing link id, 0..255 (default 0; 1 with --standby): each edge its own",
    )


def _edge_id(text: str) -> str:
    try:
        check_vehicle_id(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: one key chunk (letters, digits, _ . -)"
        ) from None
    return text


def _link_id(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"{text!r}: an integer 0..255")
    return int(text)


def key(prefix: str, vehicle: str, role: str, edge_id: str = "*") -> str:
    return f"{prefix}/{vehicle}/{role}/{edge_id}"


def active_edges(session, prefix: str, vehicle: str, timeout_s: float = 1.0) -> set[str]:
    """The ids of the edges that hold the vehicle's active token now."""
    replies = session.liveliness().get(key(prefix, vehicle, ACTIVE), timeout=timeout_s)
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}


def declare(session, prefix: str, vehicle: str, role: str, edge_id: str):
    """Our liveliness token in `role`; undeclared with the session (or by the process's end)."""
    return session.liveliness().declare_token(key(prefix, vehicle, role, edge_id))


def check_standby_bus(cfg: BusConfig) -> None:
    if not cfg.enabled or not cfg.connect:
        raise ConfigError(
            "--standby follows the active edge through a zenoh router: it needs the bus on "
            '(--bus on) and connect endpoints in the bus config (e.g. mode = "client", '
            'connect = ["tcp/ROUTER:7447"])'
        )


class Follower:
    """What a standby hears of the active edge, kept up to date by zenoh's threads."""

    def __init__(self, session, prefix: str, vehicle: str, edge_id: str) -> None:
        import zenoh

        from edgempc.bus_encoding import decode_sample

        self._decode, self._zenoh = decode_sample, zenoh
        self.changed = threading.Event()
        self._lock = threading.Lock()
        self._f = Followed()
        base = f"{prefix}/{vehicle}"
        live = session.liveliness()
        self._subs = [
            live.declare_subscriber(key(prefix, vehicle, ACTIVE), self._on_token, history=True),
            session.declare_subscriber(f"{base}/mission_event", self._on_event),
            session.declare_subscriber(f"{base}/command", self._on_command),
        ]
        self._token = declare(session, prefix, vehicle, STANDBY, edge_id)

    def snapshot(self) -> Followed:
        with self._lock:
            return self._f

    def _update(self, **changes) -> None:
        import dataclasses

        with self._lock:
            self._f = dataclasses.replace(self._f, **changes)
        self.changed.set()

    def _on_token(self, sample) -> None:
        edge = str(sample.key_expr).rsplit("/", 1)[-1]
        active = set(self.snapshot().active)
        if sample.kind == self._zenoh.SampleKind.PUT:
            active.add(edge)
        else:
            active.discard(edge)
        self._update(active=frozenset(active), seen_active=True)

    def _payload(self, sample) -> dict | None:
        try:
            return self._decode(sample.payload.to_bytes())[0]
        except ValueError:
            return None

    def _on_event(self, sample) -> None:
        ev = self._payload(sample)
        kind = ev.get("event") if ev else None
        if kind in ("start", "switch", "end"):
            self._update(**{kind if kind != "end" else "ended": ev})

    def _on_command(self, sample) -> None:
        c = self._payload(sample)
        if c and isinstance(c.get("u"), list):
            self._update(last_u=tuple(float(v) for v in c["u"]))


def run_standby(settings, build, edge_id: str, stop: threading.Event, progress) -> int:
    """Follow until the active edge dies, then fly on (or, if it never took off, from the
    start); step back and follow again if it returns before the vehicle took us. `build()`
    makes a fresh (node, close) pair with our link and log; returns the edge's exit code."""
    from edgempc.bus import EdgeBus
    from edgempc.bus_session import open_session

    cfg = settings.bus
    check_standby_bus(cfg)
    vehicle = settings.vehicle_id or f"vehicle{settings.controller.target_system}"
    session = open_session(cfg.for_tool())
    follower = Follower(session, cfg.key_prefix, vehicle, edge_id)
    node, close = build()
    node.warmup()
    progress(f"edge {edge_id}: standing by for {vehicle}")
    try:
        while not stop.is_set():
            f = follower.snapshot()
            what = decide(f, edge_id)
            if what == FOLLOW:
                follower.changed.wait(0.1)
                follower.changed.clear()
                continue
            if what == DONE:
                why = f.ended.get("reason")
                progress(f"edge {edge_id}: the active edge ended the flight: {why}")
                return 0
            bus = EdgeBus(vehicle, cfg, source=edge_id)
            token = declare(bus.session, cfg.key_prefix, vehicle, ACTIVE, edge_id)
            node.telemetry.bus = bus
            takeover = None
            if what != FLY_FROM_START:
                mission, t0 = flight_of(f, settings.mission)
                events = [f.start] + ([f.switch] if f.switch else [])
                takeover = TakeOver(
                    mission, t0, events, f.last_u, f.active, lambda: _other(follower, edge_id)
                )
                progress(f"edge {edge_id}: the active edge is gone: taking the flight over")
            result = node.run(takeover)
            if not result.reason.startswith("yielded"):
                publish_end(bus, result)
                bus.close()
                return 0 if result.completed else EXIT_FLIGHT
            token.undeclare()  # stepped back: follow again, on a fresh link and log
            bus.close()
            close()
            node, close = build()
            node.warmup()
        return EXIT_FLIGHT  # stopped by a signal while standing by
    finally:
        close()
        session.close()


def _other(follower: Follower, edge_id: str) -> str | None:
    """Another edge that holds the active token now, if any."""
    return next(iter(follower.snapshot().active - {edge_id}), None)


def publish_end(bus, result) -> None:
    """The edge's end, for a standby: a flight that ended is not failed over."""
    bus.publish("mission_event", {"event": "end", "completed": result.completed,
                                  "reason": result.reason})  # fmt: skip


def log_name(edge_id: str | None) -> str:
    return "edge.mcap" if edge_id is None else f"edge-{edge_id}.mcap"


def log_path(out: str | Path, edge_id: str | None) -> Path:
    return Path(out) / log_name(edge_id)
