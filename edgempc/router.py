"""`edgempc router`: a Zenoh router (the `eclipse-zenoh` package's router mode), the hub the
edges' and tools' sessions join by endpoint when they run on different hosts.

Edges connect to it as clients (`mode = "client"`, `connect = ["tcp/ROUTER:7447"]` in their bus
TOML); `watch`, `record` and `mission` dial it with `--connect`. Multicast and gossip scouting
stay off: every session names its endpoint, so nothing is broadcast and hosts (or network
namespaces) without multicast work. The Kubernetes manifests deploy the same router as
`eclipse/zenoh` (zenohd), with the same listen endpoint and scouting off.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from configs.loader import ConfigError
from edgempc.bus_config import BusConfig, _check_endpoint
from edgempc.bus_session import open_session

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN})",
    )


def router_config(listen: list[str] | None) -> BusConfig:
    endpoints = tuple(listen or (DEFAULT_LISTEN,))
    for i, ep in enumerate(endpoints):
        try:
            _check_endpoint(f"--listen[{i}]", ep)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return BusConfig(enabled=True, mode="router", listen=endpoints, connect=())


def main(args: argparse.Namespace) -> int:
    cfg = router_config(args.listen)
    session = open_session(cfg)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda _s, _f: stop.set())
    print(f"router: zenoh router listening on {', '.join(cfg.listen)}", file=sys.stderr, flush=True)
    while not stop.wait(0.5):  # a timed wait: the handler runs between waits
        pass
    session.close()
    return 0
