"""The edge's side of the Zenoh bus beside the MAVLink link: live telemetry out, mission steering
and status in.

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

Mission steering: the payload is the JSON equivalent of a mission TOML file (the keys of
`MissionConfig`), validated exactly as a file is, so the refusal reason is the loader's message
and names the offending key. Accepted: `{"accepted": true, "name": ...}`; refused:
`{"accepted": false, "reason": ...}`. A `get` receives the verdict as its reply; every verdict
(get or put) is also published on `mission/reply` with `via` = "query" or "put".

The settings are `edgempc.bus_config`, a sample's bytes `edgempc.bus_encoding`, the asking side
(`send_mission`, `query_status`) `edgempc.bus_query`.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from configs.loader import ConfigError, from_dict
from edge_controller.missions import MissionConfig
from edgempc.bus_config import BusConfig, check_vehicle_id
from edgempc.bus_encoding import encode
from edgempc.bus_session import open_session
from edgempc.json_out import dumps_bytes

TOPICS = ("state", "estimate", "command", "reference", "prediction", "latency", "failsafe")
_STOP = object()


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
        # its locking in Python, paid in the control loop every period; deque.append and
        # Lock.release are C calls. `python -m bench.bus` measures what the bus costs the loop.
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
