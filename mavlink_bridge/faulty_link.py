"""Seeded network fault injection in real time: `FaultyLink`, a `Link` wrapper that delays,
jitters, loses, duplicates, reorders, corrupts and blacks out datagrams, repeatably.

It is for testing the edge controller and the onboard failsafe against a bad network without
root, `tc netem` or a second machine. All faults are applied on the EDGE side by wrapping the
edge's link: what the edge sends is the *downlink* (edge -> vehicle), what it receives is the
*uplink* (vehicle -> edge). It works on opaque bytes and must not import pymavlink (or the codec):
the vehicle never sees it and the bridge does not depend on it. The model and its order of
faults are in `mavlink_bridge.fault_model`, the settings in `mavlink_bridge.fault_settings`.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable

from mavlink_bridge.fault_model import NS_PER_MS, NS_PER_S, FaultDirection, LinkCounters
from mavlink_bridge.fault_settings import LinkFaults
from mavlink_bridge.link import Datagram, Link


class FaultyLink:
    """A `Link` that applies `LinkFaults` to an inner link (the edge's).

    `send` never blocks: it decides the datagram's fate at once and, if the downlink has any
    delay, jitter or reordering, a daemon thread hands it to ``inner.send`` when due; otherwise
    it is sent straight away on the caller's thread. It returns True whenever the simulated
    network accepted the datagram, including ones it then loses (a UDP sender cannot see loss),
    the inner result when sent straight away, and False after `close`.

    `recv` returns uplink datagrams once due, stamped (``t_rx_ns``) with the time the simulated
    network delivered them (inner stamp + delay). `clock_ns` must be the clock of the inner
    link's stamps (CLOCK_MONOTONIC for the links in `link.py`); tests may pass a fake one when
    no delay is configured. Like the links it wraps, call `send` from one thread at a time and
    `recv` from one thread at a time (they may be different threads).
    """

    def __init__(
        self, inner: Link, faults: LinkFaults, clock_ns: Callable[[], int] = time.monotonic_ns
    ) -> None:
        self.inner = inner
        self.faults = faults
        self.clock_ns = clock_ns
        self.is_stream = inner.is_stream
        # The inner link's peer lock (udpin): faults sit between it and the endpoint that judges.
        self.peer_lock = getattr(inner, "peer_lock", None)
        self.counters = LinkCounters()
        self._up = FaultDirection(faults.uplink, faults.seed, 1, self.counters.uplink)
        self._down = FaultDirection(faults.downlink, faults.seed, 2, self.counters.downlink)
        self._up_active = faults.uplink.enabled or bool(faults.blackouts_s)
        self._down_active = (
            faults.downlink.enabled or bool(faults.blackouts_s) or bool(faults.spikes_s)
        )
        self._windows_ns: tuple[tuple[int, int], ...] = ()
        self._spikes_ns: tuple[tuple[int, int, int], ...] = ()
        # Heap tie-breaks: equal due times keep the order they were admitted.
        self._up_seq = itertools.count()
        self._down_seq = itertools.count()
        # Uplink, touched only by recv's caller: (due, tie-break, bytes, source).
        self._held: list[tuple[int, int, bytes, object]] = []
        self._queue: list[tuple[int, int, bytes]] = []  # downlink, shared with the thread
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        if faults.downlink.timed or faults.spikes_s:
            self._thread = threading.Thread(
                target=self._run_downlink, name="faultylink-downlink", daemon=True
            )
            self._thread.start()

    def set_origin(self, t_mono_ns: int) -> None:
        """Blackout windows count from here; before it is called, nothing is blacked out."""
        self._windows_ns = tuple(
            (
                t_mono_ns + round(start * NS_PER_S),
                t_mono_ns + round((start + length) * NS_PER_S),
            )
            for start, length in self.faults.blackouts_s
        )
        self._spikes_ns = tuple(
            (
                t_mono_ns + round(start * NS_PER_S),
                t_mono_ns + round((start + length) * NS_PER_S),
                round(extra * NS_PER_MS),
            )
            for start, length, extra in self.faults.spikes_s
        )

    def _spike_ns(self, t_ns: int) -> int:
        return sum(extra for lo, hi, extra in self._spikes_ns if lo <= t_ns < hi)

    def _blacked_out(self, t_ns: int) -> bool:
        return any(lo <= t_ns < hi for lo, hi in self._windows_ns)

    # -- downlink -------------------------------------------------------------------------

    def send(self, data: bytes) -> bool:
        if self._closed:
            return False
        c = self.counters.downlink
        if not self._down_active:
            c.sent += 1
            ok = self.inner.send(data)
            c.delivered += 1
            return ok
        now = self.clock_ns()
        copies = self._down.admit(data, now, self._blacked_out(now), self._spike_ns(now))
        if self._thread is None:
            ok = True
            for _, copy in copies:
                ok = self.inner.send(copy) and ok
                c.delivered += 1
            return ok
        with self._cond:
            for due, copy in copies:
                heapq.heappush(self._queue, (due, next(self._down_seq), copy))
            self._cond.notify()
        return True

    def _run_downlink(self) -> None:
        while True:
            with self._cond:
                while not self._closed:
                    now = self.clock_ns()
                    if self._queue and self._queue[0][0] <= now:
                        break
                    wait = (self._queue[0][0] - now) / NS_PER_S if self._queue else None
                    self._cond.wait(wait)
                if self._closed:
                    return
                batch = []
                while self._queue and self._queue[0][0] <= now:
                    batch.append(heapq.heappop(self._queue)[2])
            for data in batch:
                if self._closed:  # close() flushes nothing
                    return
                self.inner.send(data)
                self.counters.downlink.delivered += 1

    # -- uplink ---------------------------------------------------------------------------

    def recv(self, timeout_s: float) -> list[Datagram]:
        if not self._up_active:
            out = self.inner.recv(timeout_s)
            self.counters.uplink.sent += len(out)
            self.counters.uplink.delivered += len(out)
            return out
        deadline = self.clock_ns() + max(0, round(timeout_s * NS_PER_S))
        if not self.faults.uplink.timed:
            return self._recv_untimed(timeout_s, deadline)
        now = self.clock_ns()
        while True:
            wait_ns = deadline - now
            if self._held:
                wait_ns = min(wait_ns, self._held[0][0] - now)
            for dg in self.inner.recv(max(0, wait_ns) / NS_PER_S):
                for due, copy in self._up.admit(dg.data, dg.t_rx_ns, self._blacked_out(dg.t_rx_ns)):
                    heapq.heappush(self._held, (due, next(self._up_seq), copy, dg.source))
            now = self.clock_ns()
            out = []
            while self._held and self._held[0][0] <= now:
                due, _, data, source = heapq.heappop(self._held)
                out.append(Datagram(data, due, source))
            if out or now >= deadline:
                self.counters.uplink.delivered += len(out)
                return out

    def _recv_untimed(self, timeout_s: float, deadline: int) -> list[Datagram]:
        """No delay: deliver at once with the inner stamps; keep waiting if all were dropped."""
        while True:
            out = []
            for dg in self.inner.recv(timeout_s):
                copies = self._up.admit(dg.data, dg.t_rx_ns, self._blacked_out(dg.t_rx_ns))
                out.extend(
                    dg if copy is dg.data else Datagram(copy, dg.t_rx_ns, dg.source)
                    for _, copy in copies
                )
            remaining = deadline - self.clock_ns()
            if out or remaining <= 0:
                self.counters.uplink.delivered += len(out)
                return out
            timeout_s = remaining / NS_PER_S

    @property
    def sock(self):
        """The socket a wait on several links selects on (the inner link's)."""
        return self.inner.sock

    def next_release_ns(self) -> int | None:
        """When the first delayed datagram is due (CLOCK_MONOTONIC ns), None if none is held:
        a wait on several links must wake for it, as no socket will say so."""
        return self._held[0][0] if self._held else None

    def close(self) -> None:
        """Stop the downlink thread, discarding anything still held, then close the inner link."""
        with self._cond:
            self._closed = True
            self._queue.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self._held.clear()
        self.inner.close()
