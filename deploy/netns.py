"""Hosts as Linux network namespaces: each "host" its own network stack, all joined on one
private LAN, so the two-host commands (and the Zenoh router, and a standby edge) run as they
would on separate machines. Needs root and iproute2 (`ip netns`, veth pairs).

The LAN is a bridge inside the first host (the router's, in our topology); every other host
has a veth pair whose far end is enslaved to that bridge. Addresses are 10.19.0.<n>/24, host n
in the order given, from 1. The namespaces of one topology share a prefix unique to the run,
so parallel test workers do not collide; `down` deletes them all, their links with them.

What no namespace changes: the kernel's clocks. CLOCK_MONOTONIC is one clock across the
hosts, so the exact vehicle-edge clock offset is known (the report shows TIMESYNC's estimate
beside it); the hosts also share the hostname and the file system.

    python -m deploy.netns up --prefix em1 router vehicle edge standby   # prints the addresses
    ip netns exec em1-edge edgempc edge --connect udpin:0.0.0.0:14540 ...
    python -m deploy.netns down --prefix em1
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field

SUBNET = "10.19.0"
BRIDGE = "br19"


class NetnsError(RuntimeError):
    """Namespaces cannot be made here; the message says exactly why."""


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *(("netns", "exec", ns, "ip") if ns else ()), *args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise NetnsError(f"`{' '.join(cmd)}` failed: {done.stderr.strip() or done.returncode}")


def unavailable() -> str | None:
    """Why namespaces cannot be made on this machine, or None if they can."""
    if os.name != "posix" or not sys.platform.startswith("linux"):
        return f"network namespaces are Linux only (this is {sys.platform})"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on PATH"
    if os.geteuid() != 0:
        return f"network namespaces need root (running as uid {os.geteuid()})"
    probe = f"em-probe-{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except NetnsError as exc:
        return str(exc)
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


@dataclass
class Topology:
    """Hosts `names` under `prefix`: `ns(name)` is the namespace, `addr(name)` its address."""

    prefix: str
    names: tuple[str, ...]
    made: list[str] = field(default_factory=list)  # namespaces created (deleted by down)

    def ns(self, name: str) -> str:
        return f"{self.prefix}-{name}"

    def addr(self, name: str) -> str:
        return f"{SUBNET}.{self.names.index(name) + 1}"

    def exec_argv(self, name: str, argv: list[str]) -> list[str]:
        """`argv` run inside host `name`."""
        return ["ip", "netns", "exec", self.ns(name), *argv]

    def up(self) -> Topology:
        if len(self.names) < 2 or len(set(self.names)) != len(self.names):
            raise NetnsError(f"need two or more distinct host names, got {self.names}")
        try:
            lan = self.names[0]
            for name in self.names:
                _ip("netns", "add", self.ns(name))
                self.made.append(self.ns(name))
                _ip("link", "set", "lo", "up", ns=self.ns(name))
            _ip("link", "add", BRIDGE, "type", "bridge", ns=self.ns(lan))
            _ip("addr", "add", f"{self.addr(lan)}/24", "dev", BRIDGE, ns=self.ns(lan))
            _ip("link", "set", BRIDGE, "up", ns=self.ns(lan))
            for i, name in enumerate(self.names[1:], start=1):
                # Interface names are per namespace: only the pair's creation needs unique ones.
                host_end, lan_end = f"{self.prefix[:6]}h{i}", f"{self.prefix[:6]}l{i}"
                _ip("link", "add", host_end, "type", "veth", "peer", "name", lan_end)
                _ip("link", "set", host_end, "netns", self.ns(name), "name", "eth0")
                _ip("link", "set", lan_end, "netns", self.ns(lan))
                _ip("link", "set", lan_end, "master", BRIDGE, ns=self.ns(lan))
                _ip("link", "set", lan_end, "up", ns=self.ns(lan))
                _ip("addr", "add", f"{self.addr(name)}/24", "dev", "eth0", ns=self.ns(name))
                _ip("link", "set", "eth0", "up", ns=self.ns(name))
        except BaseException:
            self.down()
            raise
        return self

    def down(self) -> None:
        """Delete every namespace of the prefix (their veths go with them); never raises."""
        names = set(self.made) | {self.ns(n) for n in self.names}
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        names |= {line.split()[0] for line in listed.splitlines() if line.startswith(self.prefix)}
        for ns in sorted(names):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.made.clear()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.netns", description=__doc__.split("\n")[0])
    p.add_argument("action", choices=("up", "down"))
    p.add_argument("--prefix", default="em")
    p.add_argument("hosts", nargs="*", default=["router", "vehicle", "edge", "standby"])
    args = p.parse_intermixed_args(argv)
    topo = Topology(args.prefix, tuple(args.hosts))
    if args.action == "down":
        topo.down()
        return 0
    why = unavailable()
    if why:
        print(f"netns: {why}", file=sys.stderr)
        return 2
    try:
        topo.up()
    except NetnsError as exc:
        print(f"netns: {exc}", file=sys.stderr)
        return 2
    for name in topo.names:
        print(f"{name}\t{topo.ns(name)}\t{topo.addr(name)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
