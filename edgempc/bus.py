"""A Zenoh bus beside the MAVLink link: live telemetry out, mission steering and status in.

The MAVLink link flies the vehicle; the bus only lets other programs (`edgempc watch`,
`edgempc record`, a ground station) see what the edge is doing and hand it a new mission. So
nothing here may ever stall the control loop: `EdgeBus.publish` is a queue put (a full queue
drops and counts), and the JSON encoding and the zenoh put happen on one background thread.

Keys (`<prefix>` is `key_prefix`, "edgempc" by default):

| key | who | what |
|---|---|---|
| `<prefix>/<vehicle>/<topic>` | the edge, `publish` | telemetry (topics in `TOPICS`) |
| `<prefix>/<vehicle>/mission` | anyone: put or get | a new mission (subscriber and queryable) |
| `<prefix>/<vehicle>/mission/reply` | the edge | the verdict on every mission received |
| `<prefix>/<vehicle>/status` | anyone: get | the latest dict the edge gave `set_status` |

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

Mission steering: the payload is the JSON equivalent of a mission TOML file (the keys of
`MissionConfig`), validated exactly as a file is, so the refusal reason is the loader's message
and names the offending key. Accepted: `{"accepted": true, "name": ...}`; refused:
`{"accepted": false, "reason": ...}`. A `get` receives the verdict as its reply; every verdict
(get or put) is also published on `mission/reply` with `via` = "query" or "put".
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import math
import re
import threading
import time
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any, Literal

import zenoh

from configs.loader import CONFIG_DIR, ConfigError, check_range, from_dict, load
from edge_controller.missions import MissionConfig
from edgempc.json_out import dumps_bytes, nan_to_null

BUS_CONFIG_PATH = CONFIG_DIR / "bus.toml"
TOPICS = ("state", "estimate", "command", "reference", "prediction", "latency", "failsafe")
RESERVED = ("seq", "t_pub_wall_ns", "src", "t_src_ns")
_STOP = object()
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


class BusError(RuntimeError):
    """The bus cannot be opened (nobody at a connect endpoint, a listen port taken...)."""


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


def check_vehicle_id(vehicle_id: str) -> None:
    if not isinstance(vehicle_id, str) or not _KEY_CHUNK.match(vehicle_id):
        raise ValueError(
            f"vehicle_id must be one key chunk (letters, digits, _ . -), got {vehicle_id!r}"
        )


def _json_default(obj: Any) -> Any:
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
    default = lambda obj: nan_to_null(_json_default(obj))  # noqa: E731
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


def _parse_json_object(payload: zenoh.ZBytes | None, where: str) -> dict[str, Any]:
    if payload is None or len(payload) == 0:
        raise ConfigError(f"{where}: empty payload; send a JSON object with the mission's keys")
    try:
        data = json.loads(payload.to_bytes())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: must be a JSON object, got {type(data).__name__}")
    return data


@dataclass
class BusCounters:
    published: int = 0  # handed to zenoh
    dropped: int = 0  # refused by the full queue
    encode_errors: int = 0  # payloads JSON could not encode (dropped, counted)
    put_errors: int = 0  # zenoh refused the put (session closing, ...)
    missions_accepted: int = 0
    missions_refused: int = 0
    status_queries: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)  # seq handed out per topic


class EdgeBus:
    """The edge's side of the bus. Every public method returns at once (see module docstring).

    Threads: `publish`, `set_status` and `poll_mission` are called from the control loop; the
    sender thread encodes and puts; zenoh's own threads run the mission and status callbacks.
    """

    def __init__(self, vehicle_id: str, cfg: BusConfig, source: str = "edge") -> None:
        check_vehicle_id(vehicle_id)
        check_vehicle_id(source)
        self.vehicle_id = vehicle_id
        self.cfg = cfg
        self.source = source
        self.base = f"{cfg.key_prefix}/{vehicle_id}"
        self.counters = BusCounters()
        # A deque and a lock used as a binary semaphore rather than queue.Queue: Queue.put runs
        # its locking in Python and costs ~35 us when the loop calls it cold every period on a
        # small VM; deque.append plus Lock.release are C calls (~2 us).
        self._queue: collections.deque = collections.deque()
        self._wake = threading.Lock()
        self._wake.acquire()
        self._seq: dict[str, itertools.count] = {}
        self._lock = threading.Lock()
        self._mission: MissionConfig | None = None
        self._status: dict[str, Any] = {}
        self._t_status_ns: int | None = None
        self._closed = False
        self._congestion = (
            zenoh.CongestionControl.BLOCK
            if cfg.congestion_control == "block"
            else zenoh.CongestionControl.DROP
        )
        self.session = open_session(cfg)
        self._publishers: dict[str, zenoh.Publisher] = {}
        mission_key = f"{self.base}/mission"
        self._mission_sub = self.session.declare_subscriber(mission_key, self._on_mission_put)
        self._mission_q = self.session.declare_queryable(mission_key, self._on_mission_query)
        self._status_q = self.session.declare_queryable(f"{self.base}/status", self._on_status)
        self._thread = threading.Thread(target=self._run, name=f"bus:{vehicle_id}", daemon=True)
        self._thread.start()

    # ---- control-loop side ---------------------------------------------------------------
    def publish(
        self, topic: str, payload: dict[str, Any], publish_time_ns: int | None = None
    ) -> None:
        """Queue one sample on `<prefix>/<vehicle>/<topic>`; never blocks. Like McapLog.log, the
        dict (and its arrays) must not be changed after the call: it is encoded later."""
        if self._closed:
            return
        counter = self._seq.get(topic)
        if counter is None:
            counter = self._seq.setdefault(topic, itertools.count(1))
        seq = next(counter)
        if len(self._queue) >= self.cfg.queue_size:
            self.counters.dropped += 1
            return
        self._queue.append((topic, payload, seq, time.time_ns(), publish_time_ns))
        self._notify()

    def _notify(self) -> None:
        if self._wake.locked():
            with contextlib.suppress(RuntimeError):  # another thread released it first
                self._wake.release()

    def poll_mission(self) -> MissionConfig | None:
        """The newest accepted mission not yet taken, or None (latest wins)."""
        if self._mission is None:
            return None
        with self._lock:
            mission, self._mission = self._mission, None
        return mission

    def set_status(self, status: dict[str, Any]) -> None:
        """What `<prefix>/<vehicle>/status` answers from now on (a shallow copy is kept)."""
        snapshot = dict(status)
        with self._lock:
            self._status, self._t_status_ns = snapshot, time.time_ns()

    @property
    def dropped(self) -> int:
        return self.counters.dropped

    def stats(self) -> dict[str, Any]:
        c = self.counters
        return {
            "published": c.published,
            "dropped": c.dropped,
            "encode_errors": c.encode_errors,
            "put_errors": c.put_errors,
            "missions_accepted": c.missions_accepted,
            "missions_refused": c.missions_refused,
            "status_queries": c.status_queries,
            "queued": len(self._queue),
            "last_seq": dict(c.by_topic),
        }

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued (up to `timeout_s`), then undeclare and close. Safe twice."""
        if self._closed:
            return
        self._closed = True
        self._queue.append(_STOP)
        self._notify()
        self._thread.join(timeout_s)
        with contextlib.suppress(zenoh.ZError):
            self.session.close()

    def __enter__(self) -> EdgeBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ---- sender thread -------------------------------------------------------------------
    def _publisher(self, topic: str) -> zenoh.Publisher:
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(
                f"{self.base}/{topic}",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=self._congestion,
            )
            self._publishers[topic] = pub
        return pub

    def _run(self) -> None:
        while True:
            try:
                item = self._queue.popleft()
            except IndexError:
                self._wake.acquire(timeout=0.5)  # released by publish; the timeout is a backstop
                continue
            if item is _STOP:
                return
            topic, payload, seq, t_wall_ns, t_src_ns = item
            try:
                data = encode(
                    payload, seq=seq, t_pub_wall_ns=t_wall_ns, src=self.source, t_src_ns=t_src_ns
                )
            except (TypeError, ValueError):
                self.counters.encode_errors += 1
                continue
            try:
                self._publisher(topic).put(data)
            except zenoh.ZError:
                self.counters.put_errors += 1
                continue
            self.counters.published += 1
            self.counters.by_topic[topic] = seq

    # ---- zenoh callbacks -----------------------------------------------------------------
    def _verdict(self, payload: zenoh.ZBytes | None, via: str) -> dict[str, Any]:
        try:
            data = _parse_json_object(payload, "bus mission")
            mission = from_dict(MissionConfig, data, where="bus mission")
        except ConfigError as exc:
            self.counters.missions_refused += 1
            verdict: dict[str, Any] = {"accepted": False, "reason": str(exc)}
        else:
            with self._lock:
                self._mission = mission
            self.counters.missions_accepted += 1
            verdict = {"accepted": True, "name": mission.name}
        self.publish("mission/reply", verdict | {"via": via})
        return verdict

    def _on_mission_put(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._verdict(sample.payload, "put")

    def _on_mission_query(self, query: zenoh.Query) -> None:
        verdict = self._verdict(query.payload, "query")
        query.reply(self._mission_q.key_expr, dumps_bytes(verdict))

    def _on_status(self, query: zenoh.Query) -> None:
        self.counters.status_queries += 1
        with self._lock:
            status, t_ns = self._status, self._t_status_ns
        body = dict(status) | {"vehicle_id": self.vehicle_id, "t_set_wall_ns": t_ns}
        try:
            data = encode(body)
        except (TypeError, ValueError) as exc:
            query.reply_err(f"status not JSON-encodable: {exc}".encode())
            return
        query.reply(self._status_q.key_expr, data)


# ---- client side ---------------------------------------------------------------------------
def request(
    session: zenoh.Session,
    key: str,
    payload: dict[str, Any] | None = None,
    timeout_s: float = 2.0,
) -> list[dict[str, Any]]:
    """`get` on `key` (optionally with a JSON payload); the JSON replies, errors as
    {"error": text}. An empty list means no queryable answered within `timeout_s`."""
    body = None if payload is None else dumps_bytes(payload, default=_json_default)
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


def finite_or_none(value: Any) -> float | None:
    """A float for display, or None for missing / non-finite values."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None
