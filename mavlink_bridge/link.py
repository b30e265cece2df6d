"""Byte transports behind one small interface: connect/send/recv(timeout)/close.

Connection strings follow pymavlink's: `udpin:HOST:PORT` (listen on a port bound exclusively;
replies go to one locked peer, see mavlink_bridge.peer), `udpout:HOST:PORT` (send to
HOST:PORT, receive the replies), `udp:` (= udpin) and `tcp:HOST:PORT` (client). We do not use
`mavutil.mavlink_connection` because it cannot report when a datagram arrived and it picks the
MAVLink version from the environment; here every datagram carries the kernel's receive stamp
(SO_TIMESTAMPNS) mapped onto CLOCK_MONOTONIC, so latency figures do not include the time the
receiving loop spent solving.

Sending never raises on the network's account (a peer not up yet, a full buffer): it counts.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Protocol

from mavlink_bridge.peer import PEER_SILENCE_S, Address, PeerLock, Verdict

# Linux value; Python's socket module does not always export it.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_SCM_TIMESTAMPNS = _SO_TIMESTAMPNS
# Linux: the socket's count of datagrams dropped for a full receive buffer, as ancillary data.
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class Datagram:
    data: bytes
    t_rx_ns: int  # receiver's CLOCK_MONOTONIC, nanoseconds
    # Who sent it, on a link that locks on to a peer (udpin); None where that does not apply.
    source: Address | None = None


class Link(Protocol):
    """What the MAVLink endpoint needs from a transport."""

    is_stream: bool

    def send(self, data: bytes) -> bool: ...

    def recv(self, timeout_s: float) -> list[Datagram]: ...

    def close(self) -> None: ...


class ConnectionStringError(ValueError):
    pass


@dataclass(frozen=True)
class Endpoint:
    scheme: str  # "udpin" | "udpout" | "tcp"
    host: str
    port: int


def parse_connection(conn: str) -> Endpoint:
    """'udpin:0.0.0.0:14540' -> Endpoint('udpin', '0.0.0.0', 14540), with a clear error."""
    parts = conn.split(":")
    if len(parts) != 3:
        raise ConnectionStringError(
            f"connection string {conn!r}: expected SCHEME:HOST:PORT, e.g. udpin:0.0.0.0:14540"
        )
    scheme, host, port_s = parts
    scheme = {"udp": "udpin"}.get(scheme, scheme)
    if scheme not in ("udpin", "udpout", "tcp"):
        raise ConnectionStringError(
            f"connection string {conn!r}: scheme {parts[0]!r} not supported"
            " (udpin, udpout, udp, tcp)"
        )
    try:
        port = int(port_s)
    except ValueError:
        raise ConnectionStringError(
            f"connection string {conn!r}: port {port_s!r} is not a number"
        ) from None
    if not 0 <= port <= 65535:
        raise ConnectionStringError(f"connection string {conn!r}: port {port} out of 0..65535")
    return Endpoint(scheme, host or "0.0.0.0", port)


def nth_connection(conn: str, i: int) -> str:
    """The connection of vehicle i (0-based) of a fleet on consecutive ports, PX4's
    multi-vehicle convention: 'udpout:127.0.0.1:14540', 2 -> 'udpout:127.0.0.1:14542'."""
    ep = parse_connection(conn)
    if ep.port == 0 and i:
        raise ConnectionStringError(f"connection string {conn!r}: port 0 cannot be numbered on")
    if ep.port + i > 65535:
        raise ConnectionStringError(f"connection string {conn!r}: port {ep.port + i} out of range")
    return f"{ep.scheme}:{ep.host}:{ep.port + i}"


def _mono_from_realtime_ns(t_real_ns: int) -> int:
    return t_real_ns - (time.time_ns() - time.monotonic_ns())


class UdpLink:
    """UDP in either direction; one datagram per MAVLink frame."""

    is_stream = False

    def __init__(
        self,
        endpoint: Endpoint,
        max_batch: int = 256,
        peer: Address | None = None,
        peer_silence_s: float = PEER_SILENCE_S,
    ) -> None:
        """`peer` (udpin only): talk to this address alone, from the start and for good."""
        if peer is not None and endpoint.scheme != "udpin":
            where = f"{endpoint.scheme}:{endpoint.host}:{endpoint.port}"
            raise ConnectionError(f"{where}: a configured peer is for udpin links only")
        self.endpoint = endpoint
        self.max_batch = max_batch  # datagrams returned by one recv() at most
        self.kernel_drops = 0  # datagrams the kernel dropped for a full receive buffer
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        with contextlib.suppress(OSError):  # not on every platform; then drops stay 0
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            self._kernel_stamps = True
        except OSError:
            self._kernel_stamps = False
        self._peer: Address | None = None
        # udpin: who we talk to is decided by the lock (the endpoint adopts candidates).
        self.peer_lock: PeerLock | None = None
        if endpoint.scheme == "udpin":
            configured = _resolve("udpin", *peer) if peer is not None else None
            self.peer_lock = PeerLock(configured, peer_silence_s)
            self._bind_exclusive(endpoint)
        else:
            self._peer = _resolve("udpout", endpoint.host, endpoint.port)
            self.sock.bind(("", 0))
        self.sock.setblocking(False)
        self.send_errors = 0
        self.sent = 0

    def _bind_exclusive(self, endpoint: Endpoint) -> None:
        """No SO_REUSEADDR: a second process on our port (a stale edge, a second vehicle)
        would otherwise share, or take, the traffic of this run."""
        try:
            self.sock.bind((endpoint.host, endpoint.port))
        except OSError as exc:
            self.sock.close()
            where = f"udpin:{endpoint.host}:{endpoint.port}"
            if exc.errno == errno.EADDRINUSE:
                raise ConnectionError(f"{where}: port already in use by another process") from None
            raise ConnectionError(f"{where}: {exc.strerror or exc}") from None

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    @property
    def peer(self) -> Address | None:
        return self.peer_lock.peer if self.peer_lock is not None else self._peer

    def send(self, data: bytes) -> bool:
        peer = self.peer
        if peer is None:  # udpin before anyone spoke to us: nobody to send to
            self.send_errors += 1
            return False
        try:
            self.sock.sendto(data, peer)
        except OSError:
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def recv(self, timeout_s: float) -> list[Datagram]:
        """What arrived, waiting up to `timeout_s` for the first datagram worth returning
        (foreign ones, dropped here, do not end the wait)."""
        deadline = time.monotonic() + timeout_s
        while True:
            out = self._read_batch()
            left = deadline - time.monotonic()
            if out or left <= 0:
                return out
            ready, _, _ = select.select([self.sock], [], [], left)
            if not ready:
                return out

    def _read_batch(self) -> list[Datagram]:
        out: list[Datagram] = []
        lock = self.peer_lock
        # Bounded, foreign datagrams included: under a flood the caller gets control back to
        # run its own loop (the rest waits in the socket buffer, and what overflows it is
        # counted in kernel_drops).
        for _ in range(self.max_batch):
            try:
                data, anc, _flags, addr = self.sock.recvmsg(_MAX_DATAGRAM, 128)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable reported on a later recv
                continue
            t_rx_ns = self._ancillary(anc)
            if lock is None:
                out.append(Datagram(data, t_rx_ns))
                continue
            verdict = lock.classify(addr, t_rx_ns)
            if verdict is Verdict.FOREIGN:
                continue
            if verdict is Verdict.CANDIDATE and not lock.proof_required:
                lock.adopt(addr, t_rx_ns)
            out.append(Datagram(data, t_rx_ns, addr))
        return out

    def _ancillary(self, ancillary: list) -> int:
        """The kernel receive stamp (mapped to CLOCK_MONOTONIC); notes the kernel drop count."""
        t_ns = None
        for level, kind, payload in ancillary:
            if level != socket.SOL_SOCKET:
                continue
            if kind == _SCM_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                t_ns = _mono_from_realtime_ns(sec * 1_000_000_000 + nsec)
            elif kind == _SO_RXQ_OVFL and len(payload) >= 4:
                self.kernel_drops = struct.unpack("I", payload[:4])[0]
        return t_ns if t_ns is not None else time.monotonic_ns()

    def close(self) -> None:
        self.sock.close()


class TcpLink:
    """A TCP client; MAVLink frames may span reads, so the codec parses it as a stream."""

    is_stream = True

    def __init__(self, endpoint: Endpoint, connect_timeout_s: float = 5.0) -> None:
        self.endpoint = endpoint
        try:
            self.sock = socket.create_connection((endpoint.host, endpoint.port), connect_timeout_s)
        except OSError as exc:
            raise ConnectionError(f"tcp:{endpoint.host}:{endpoint.port}: {exc}") from exc
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)
        self.send_errors = 0
        self.sent = 0

    def send(self, data: bytes) -> bool:
        try:
            self.sock.sendall(data)
        except OSError:
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def recv(self, timeout_s: float) -> list[Datagram]:
        if timeout_s > 0:
            ready, _, _ = select.select([self.sock], [], [], timeout_s)
            if not ready:
                return []
        chunks: list[Datagram] = []
        while True:
            try:
                data = self.sock.recv(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return chunks
            if not data:
                return chunks
            chunks.append(Datagram(data, time.monotonic_ns()))

    def close(self) -> None:
        self.sock.close()


class MemoryLink:
    """An in-process link (unit tests, the one-process lockstep); make two ends with
    `MemoryLink.pair()`. `clock` stamps arrivals (CLOCK_MONOTONIC ns by default)."""

    is_stream = False

    def __init__(self, clock=time.monotonic_ns) -> None:
        self.clock = clock
        self._inbox: collections.deque[Datagram] = collections.deque()
        self._cond = threading.Condition()
        self.peer_link: MemoryLink | None = None
        self.sent = 0
        self.send_errors = 0

    @classmethod
    def pair(cls, clock=time.monotonic_ns) -> tuple[MemoryLink, MemoryLink]:
        a, b = cls(clock), cls(clock)
        a.peer_link, b.peer_link = b, a
        return a, b

    def send(self, data: bytes) -> bool:
        if self.peer_link is None:
            self.send_errors += 1
            return False
        self.peer_link.deliver(data)
        self.sent += 1
        return True

    def deliver(self, data: bytes) -> None:
        with self._cond:
            self._inbox.append(Datagram(bytes(data), self.clock()))
            self._cond.notify_all()

    def recv(self, timeout_s: float) -> list[Datagram]:
        with self._cond:
            if not self._inbox and timeout_s > 0:
                self._cond.wait(timeout_s)
            out = list(self._inbox)
            self._inbox.clear()
            return out

    def close(self) -> None:
        self.peer_link = None


def _resolve(scheme: str, host: str, port: int) -> Address:
    """Resolved once: sendto with a host name would look it up for every datagram."""
    try:
        return (socket.gethostbyname(host), port)
    except OSError as exc:
        raise ConnectionError(f"{scheme}:{host}:{port}: {exc}") from exc


def open_link(
    conn: str,
    max_batch: int = 256,
    peer: Address | None = None,
    peer_silence_s: float = PEER_SILENCE_S,
) -> UdpLink | TcpLink:
    """`peer`: for udpin, the one address to talk to (else the first valid sender, replaced
    only after `peer_silence_s` of its silence)."""
    endpoint = parse_connection(conn)
    if endpoint.scheme == "tcp":
        if peer is not None:
            raise ConnectionError(f"{conn}: a configured peer is for udpin links only")
        return TcpLink(endpoint)
    try:
        return UdpLink(endpoint, max_batch, peer, peer_silence_s)
    except ConnectionError:
        raise
    except OSError as exc:
        raise ConnectionError(f"{conn}: {exc}") from exc
