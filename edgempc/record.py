"""`edgempc record`: the bus written to an MCAP file that `runlog.reader.read_log` reads.

Channel names mirror the process logs, so tools made for `edge.mcap` work on a recording:

- a sample from an EdgeBus carries `src` (its `source`, "edge" for the edge): bus key
  `<prefix>/<vehicle>/<topic>` -> MCAP topic `/<src>/<topic>`, e.g. `command` ->
  `/edge/command`, `state` -> `/edge/state`, `failsafe` -> `/edge/failsafe`, `mission/reply` ->
  `/edge/mission/reply`;
- a sample without `src` (not from an EdgeBus, e.g. a mission put by a client) -> `/bus/<topic>`
  (`/bus/mission`);
- recording all vehicles (`--vehicle '*'`, the default) prefixes each with `/<vehicle>`:
  `/uav1/edge/command`; recording one vehicle gives exactly the process log's names.

Payloads are the process log's fields (the `payload_` renaming undone, so `/edge/command` keeps
its MAVLink `seq`) plus `bus_seq` and `t_pub_wall_ns`. MCAP publish time is the source's stamp
(`t_src_ns`) when the sender gave one, else `t_pub_wall_ns`; log time is this recorder's wall
clock on arrival, as in the process logs. Metadata `bus_record` holds what was recorded and the
per-topic message and loss counts (from `bus_seq` gaps).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from configs.loader import ConfigError, to_dict
from edgempc.bus_config import BusConfig, add_tool_arguments, tool_config
from edgempc.bus_encoding import decode_sample
from edgempc.bus_session import BusError, open_session, zenoh_version
from runlog.writer import McapLog


def mcap_topic(vehicle: str, topic: str, src: str | None, with_vehicle: bool) -> str:
    """The MCAP channel for one bus sample (see the module docstring)."""
    # The edge's mission events travel as "mission_event" (its "mission" key is for steering).
    topic = "mission" if topic == "mission_event" else topic
    name = f"/{src or 'bus'}/{topic}"
    return f"/{vehicle}{name}" if with_vehicle else name


class Recorder:
    """Subscribes to `<prefix>/<vehicle>/**` and logs every sample; `close()` finishes the file."""

    def __init__(
        self,
        cfg: BusConfig,
        path: str | Path,
        vehicle: str = "*",
        session: zenoh.Session | None = None,
    ) -> None:
        self.prefix = cfg.key_prefix
        self.vehicle = vehicle
        self.with_vehicle = vehicle == "*"
        self.path = Path(path)
        self.received = 0
        self.bad_samples = 0
        self.counts: dict[str, int] = {}
        self.lost: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}
        self._meta_seen: set[str] = set()
        self._lock = threading.Lock()
        self._t_start_ns = time.time_ns()
        key = f"{self.prefix}/{vehicle}/**"
        self._own = session is None
        self.session = session or open_session(cfg)
        self.log = McapLog(
            self.path,
            metadata={
                "bus": {"key_expr": key, "zenoh": zenoh_version()}
                | {k: str(v) for k, v in to_dict(cfg).items()},
            },
        )
        self._closed = False
        self._sub = self.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._closed or sample.kind != zenoh.SampleKind.PUT:
            return
        t_rx_ns = time.time_ns()
        vid, _, topic = str(sample.key_expr)[len(self.prefix) + 1 :].partition("/")
        try:
            payload, bus = decode_sample(sample.payload.to_bytes())
        except ValueError:
            self.bad_samples += 1
            return
        if topic == "run":  # the edge's settings: the file's metadata, as in the process log
            with self._lock:
                for meta_name, data in payload.items():
                    if isinstance(data, dict) and meta_name not in self._meta_seen:
                        self._meta_seen.add(meta_name)
                        self.log.add_metadata(meta_name, data)
            return
        name = mcap_topic(vid, topic, bus.get("src"), self.with_vehicle)
        seq = bus.get("seq")
        with self._lock:
            self.received += 1
            self.counts[name] = self.counts.get(name, 0) + 1
            if isinstance(seq, int):
                last = self._last_seq.get(name)
                if last is not None and seq > last + 1:
                    self.lost[name] = self.lost.get(name, 0) + seq - last - 1
                self._last_seq[name] = seq
        if seq is not None:
            payload["bus_seq"] = seq
        if "t_pub_wall_ns" in bus:
            payload["t_pub_wall_ns"] = bus["t_pub_wall_ns"]
        stamp = bus.get("t_src_ns", bus.get("t_pub_wall_ns", t_rx_ns))
        self.log.log(name, payload, publish_time_ns=stamp if isinstance(stamp, int) else t_rx_ns)

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {
                "received": self.received,
                "bad_samples": self.bad_samples,
                "counts": dict(self.counts),
                "lost": dict(self.lost),
                "log_dropped": self.log.dropped,
            }

    def close(self) -> dict[str, Any]:
        """Stop listening, write the counts as metadata, finish the file; the final stats."""
        if not self._closed:
            self._sub.undeclare()
            self._closed = True
            stats = self.stats()
            self.log.add_metadata(
                "bus_record",
                {
                    "vehicle": self.vehicle,
                    "t_start_wall_ns": self._t_start_ns,
                    "t_end_wall_ns": time.time_ns(),
                    "received": stats["received"],
                    "bad_samples": stats["bad_samples"],
                    **{f"count:{k}": v for k, v in stats["counts"].items()},
                    **{f"lost:{k}": v for k, v in stats["lost"].items()},
                },
            )
            self.log.close()
            if self._own:
                self.session.close()
        return self.stats()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_tool_arguments(p)
    p.add_argument("--out", help="MCAP file, or a folder for bus.mcap (default runs/bus_<time>)")
    p.add_argument("--seconds", type=float, help="stop after this long (default: SIGINT/SIGTERM)")


def _out_path(out: str | None) -> Path:
    if out is None:
        return Path("runs") / f"bus_{time.strftime('%Y%m%d_%H%M%S')}.mcap"
    path = Path(out)
    return path if path.suffix == ".mcap" else path / "bus.mcap"


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    path = _out_path(args.out)
    try:
        cfg = tool_config(args)
        recorder = Recorder(cfg, path, vehicle=args.vehicle)
    except (ConfigError, BusError) as exc:
        print(f"record: {exc}", file=sys.stderr)
        return 2
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    print(f"record: {cfg.key_prefix}/{args.vehicle}/** -> {path}", file=sys.stderr, flush=True)
    try:
        stop.wait(args.seconds)
    finally:
        stats = recorder.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    lost = sum(stats["lost"].values())
    print(
        f"record: {stats['received']} messages on {len(stats['counts'])} topics, {lost} lost, "
        f"written to {path}",
        file=sys.stderr,
    )
    return 0


def main_record(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edgempc record", description=__doc__.splitlines()[0])
    add_arguments(ap)
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main_record())
