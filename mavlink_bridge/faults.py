"""Seeded network fault injection: a `Link` wrapper that delays, jitters, loses, duplicates,
reorders, corrupts and blacks out datagrams, repeatably.

It is for testing the edge controller and the onboard failsafe against a bad network without
root, `tc netem` or a second machine. All faults are applied on the EDGE side by wrapping the
edge's link: what the edge sends is the *downlink* (edge -> vehicle), what it receives is the
*uplink* (vehicle -> edge). It works on opaque bytes and must not import pymavlink (or the codec):
the vehicle never sees it and the bridge does not depend on it.

Model, per direction, applied to each datagram in this order:

1. blackout: dropped if its send time (downlink) or arrival stamp (uplink) lies in a window
   ``[origin + start, origin + start + length)``; no windows apply until `set_origin` is called.
2. burst loss (Gilbert-Elliott): a good/bad Markov chain stepped once per datagram offered; the
   datagram is lost with the current state's loss probability, then the chain moves. Mean bad
   run = 1 / p_bad_to_good datagrams; stationary loss = pi_bad*loss_bad + pi_good*loss_good
   with pi_bad = p_good_to_bad / (p_good_to_bad + p_bad_to_good).
3. independent loss with probability `loss`.
4. corruption: one byte, chosen uniformly, XORed with a non-zero value (so it always changes).
5. delay: ``delay_ms + jitter``. Jitter is ``uniform`` U(-j, +j) (the default, and what
   command-line flags should map onto; the total is clipped at 0) or ``normal`` N(0, j)
   truncated (by inverse CDF, not clipping) so the total is >= 0. With ``preserve_order`` (the
   default) a datagram is never due before the one offered just before it, as in a single FIFO
   queue, so jitter alone does not reorder; the delays are then no longer exactly the jitter
   distribution when datagrams are closer together than the jitter spread.
6. reorder: with probability `reorder` the datagram is held an extra `reorder_ms` after its FIFO
   slot, so later ones overtake it (it does not hold back those behind it).
7. duplication: with probability `duplicate` a second, identical copy is due right after it.

Every datagram offered draws the same number of random values from its direction's generator
(seeded from ``(seed, direction)``), so the same seed and the same datagram sequence give the
same decisions, and the uplink and downlink streams are independent.

Counters (`FaultyLink.counters.uplink` / `.downlink`): ``sent`` = datagrams offered;
``delivered`` = copies handed on (to the inner link's send, or returned by `recv`), duplicates
included, so once nothing is held ``delivered = sent - dropped_* + duplicated``.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from configs.loader import check_range
from mavlink_bridge.link import Datagram, Link

MAX_DELAY_MS = 10_000.0
MAX_BLACKOUT_S = 86_400.0
JITTER_DISTS = ("uniform", "normal")
_NS_PER_MS = 1_000_000
_NS_PER_S = 1_000_000_000
# Uniform draws per datagram: burst loss, burst step, loss, jitter, reorder, duplicate,
# corrupt?, corrupt position, corrupt XOR value.
_DRAWS = 9
_STD_NORMAL = NormalDist()


@dataclass(frozen=True)
class GilbertElliott:
    """Burst loss: a two-state (good/bad) Markov chain, stepped once per datagram."""

    p_good_to_bad: float = 0.0
    p_bad_to_good: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            check_range(f"burst.{name}", getattr(self, name), 0.0, 1.0)
        if self.p_good_to_bad > 0 and self.p_bad_to_good == 0:
            raise ValueError("burst.p_bad_to_good must be > 0 when p_good_to_bad > 0 (no exit)")

    @property
    def enabled(self) -> bool:
        return self.loss_good > 0 or (self.p_good_to_bad > 0 and self.loss_bad > 0)

    @property
    def stationary_loss(self) -> float:
        total = self.p_good_to_bad + self.p_bad_to_good
        pi_bad = self.p_good_to_bad / total if total > 0 else 0.0
        return pi_bad * self.loss_bad + (1.0 - pi_bad) * self.loss_good


@dataclass(frozen=True)
class DirectionFaults:
    """Faults for one direction; all zero (the default) means untouched."""

    delay_ms: float = 0.0  # fixed one-way delay added
    jitter_ms: float = 0.0  # jitter magnitude: half-width (uniform) or sigma (normal)
    jitter_dist: str = "uniform"  # "uniform": U(-j, +j); "normal": N(0, j) truncated at total 0
    loss: float = 0.0  # independent loss probability
    burst: GilbertElliott | None = None  # burst loss on top of `loss`
    duplicate: float = 0.0  # probability a datagram is delivered twice
    reorder: float = 0.0  # probability a datagram is held back an extra `reorder_ms`
    reorder_ms: float = 10.0
    corrupt: float = 0.0  # probability one random byte is flipped
    preserve_order: bool = True  # FIFO under jitter (only `reorder` reorders)

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "reorder_ms"):
            check_range(name, getattr(self, name), 0.0, MAX_DELAY_MS, "ms")
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            check_range(name, getattr(self, name), 0.0, 1.0)
        if self.jitter_dist not in JITTER_DISTS:
            raise ValueError(f"jitter_dist must be one of {JITTER_DISTS}, got {self.jitter_dist!r}")
        if self.burst is not None and not isinstance(self.burst, GilbertElliott):
            raise ValueError(f"burst must be a GilbertElliott or None, got {self.burst!r}")

    @property
    def timed(self) -> bool:
        """True if datagrams must be held (any delay, jitter or reordering)."""
        return self.delay_ms > 0 or self.jitter_ms > 0 or (self.reorder > 0 and self.reorder_ms > 0)

    @property
    def enabled(self) -> bool:
        return (
            self.timed
            or self.loss > 0
            or self.duplicate > 0
            or self.corrupt > 0
            or (self.burst is not None and self.burst.enabled)
        )


def _direction_field() -> DirectionFaults:
    return DirectionFaults()


@dataclass(frozen=True)
class LinkFaults:
    uplink: DirectionFaults = field(default_factory=_direction_field)  # vehicle -> edge
    downlink: DirectionFaults = field(default_factory=_direction_field)  # edge -> vehicle
    # (start_s, length_s) windows from the link's origin (`FaultyLink.set_origin`); both
    # directions are dropped inside them.
    blackouts_s: tuple[tuple[float, float], ...] = ()
    # (start_s, length_s, extra_ms) windows from the same origin: downlink datagrams sent inside
    # one are held back an extra `extra_ms` (a delay spike: a congested or rerouted link).
    spikes_s: tuple[tuple[float, float, float], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "blackouts_s", tuple(tuple(w) for w in self.blackouts_s))
        for i, window in enumerate(self.blackouts_s):
            if len(window) != 2:
                raise ValueError(f"blackouts_s[{i}] must be (start_s, length_s), got {window!r}")
            start, length = window
            check_range(f"blackouts_s[{i}] start", start, 0.0, MAX_BLACKOUT_S, "s")
            check_range(f"blackouts_s[{i}] length", length, 0.0, MAX_BLACKOUT_S, "s")
            if length <= 0:
                raise ValueError(f"blackouts_s[{i}] length must be > 0 s, got {length!r}")
        object.__setattr__(self, "spikes_s", tuple(tuple(w) for w in self.spikes_s))
        for i, window in enumerate(self.spikes_s):
            if len(window) != 3:
                raise ValueError(
                    f"spikes_s[{i}] must be (start_s, length_s, extra_ms), got {window!r}"
                )
            check_range(f"spikes_s[{i}] start", window[0], 0.0, MAX_BLACKOUT_S, "s")
            check_range(f"spikes_s[{i}] length", window[1], 1e-3, MAX_BLACKOUT_S, "s")
            check_range(f"spikes_s[{i}] extra", window[2], 0.0, MAX_DELAY_MS, "ms")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    @property
    def enabled(self) -> bool:
        return (
            self.uplink.enabled
            or self.downlink.enabled
            or bool(self.blackouts_s)
            or bool(self.spikes_s)
        )


def parse_spike(text: str) -> tuple[float, float, float]:
    """'8:1:500' -> (8.0, 1.0, 500.0): from 8 s after the origin, for 1 s, 500 ms extra delay."""
    parts = text.split(":")
    try:
        start, length, extra = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"delay spike {text!r}: expected START_S:LENGTH_S:EXTRA_MS") from None
    check_range("delay spike start", start, 0.0, MAX_BLACKOUT_S, "s")
    check_range("delay spike length", length, 1e-3, MAX_BLACKOUT_S, "s")
    check_range("delay spike extra", extra, 0.0, MAX_DELAY_MS, "ms")
    return start, length, extra


def parse_blackout(text: str) -> tuple[float, float]:
    """'12.5:3' -> (12.5, 3.0): a blackout starting 12.5 s after the origin, lasting 3 s."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start, length = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(
            f"blackout {text!r}: expected START_S:LENGTH_S in seconds, e.g. 12.5:3"
        ) from None
    if not (math.isfinite(start) and 0 <= start <= MAX_BLACKOUT_S):
        raise ValueError(f"blackout {text!r}: start must be in [0, {MAX_BLACKOUT_S}] s")
    if not (math.isfinite(length) and 0 < length <= MAX_BLACKOUT_S):
        raise ValueError(f"blackout {text!r}: length must be in (0, {MAX_BLACKOUT_S}] s")
    return start, length


@dataclass
class FaultCounters:
    sent: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_burst: int = 0
    dropped_blackout: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0

    @property
    def dropped(self) -> int:
        return self.dropped_loss + self.dropped_burst + self.dropped_blackout


@dataclass
class LinkCounters:
    uplink: FaultCounters = field(default_factory=FaultCounters)
    downlink: FaultCounters = field(default_factory=FaultCounters)


class _Direction:
    """One direction's random stream, burst-chain state, FIFO horizon and counters."""

    def __init__(self, faults: DirectionFaults, seed: int, index: int, counters: FaultCounters):
        self.faults = faults
        self.rng = np.random.default_rng([seed, index])
        self.counters = counters
        self.bad = False  # Gilbert-Elliott state; starts good
        self.last_due_ns = -(1 << 62)

    def admit(
        self, data: bytes, t_ns: int, blacked_out: bool, extra_ns: int = 0
    ) -> list[tuple[int, bytes]]:
        """(due_ns, bytes) for each copy to deliver; [] if dropped."""
        f, c = self.faults, self.counters
        c.sent += 1
        if not f.enabled:
            if blacked_out:
                c.dropped_blackout += 1
                return []
            return [(t_ns + extra_ns, data)]
        u = self.rng.random(_DRAWS)
        burst_lost = False
        if f.burst is not None:
            g = f.burst
            burst_lost = bool(u[0] < (g.loss_bad if self.bad else g.loss_good))
            self.bad = bool(u[1] >= g.p_bad_to_good) if self.bad else bool(u[1] < g.p_good_to_bad)
        if blacked_out:
            c.dropped_blackout += 1
            return []
        if burst_lost:
            c.dropped_burst += 1
            return []
        if u[2] < f.loss:
            c.dropped_loss += 1
            return []
        if u[6] < f.corrupt and data:
            buf = bytearray(data)
            buf[int(u[7] * len(buf))] ^= 1 + int(u[8] * 255)
            data = bytes(buf)
            c.corrupted += 1
        due = t_ns + extra_ns + round(self._delay_ms(u[3]) * _NS_PER_MS)
        if f.preserve_order:
            due = max(due, self.last_due_ns)
            self.last_due_ns = due
        if u[4] < f.reorder:
            due += round(f.reorder_ms * _NS_PER_MS)
            c.reordered += 1
        if u[5] < f.duplicate:
            c.duplicated += 1
            return [(due, data), (due, data)]
        return [(due, data)]

    def _delay_ms(self, u: float) -> float:
        f = self.faults
        if f.jitter_ms <= 0:
            return f.delay_ms
        if f.jitter_dist == "uniform":
            return max(0.0, f.delay_ms + f.jitter_ms * (2.0 * u - 1.0))
        lo = _STD_NORMAL.cdf(-f.delay_ms / f.jitter_ms)  # truncate so the total is >= 0
        p = min(max(lo + u * (1.0 - lo), 1e-12), 1.0 - 1e-12)
        return max(0.0, f.delay_ms + f.jitter_ms * _STD_NORMAL.inv_cdf(p))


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
        self._up = _Direction(faults.uplink, faults.seed, 1, self.counters.uplink)
        self._down = _Direction(faults.downlink, faults.seed, 2, self.counters.downlink)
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
                t_mono_ns + round(start * _NS_PER_S),
                t_mono_ns + round((start + length) * _NS_PER_S),
            )
            for start, length in self.faults.blackouts_s
        )
        self._spikes_ns = tuple(
            (
                t_mono_ns + round(start * _NS_PER_S),
                t_mono_ns + round((start + length) * _NS_PER_S),
                round(extra * _NS_PER_MS),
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
                    wait = (self._queue[0][0] - now) / _NS_PER_S if self._queue else None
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
        deadline = self.clock_ns() + max(0, round(timeout_s * _NS_PER_S))
        if not self.faults.uplink.timed:
            return self._recv_untimed(timeout_s, deadline)
        now = self.clock_ns()
        while True:
            wait_ns = deadline - now
            if self._held:
                wait_ns = min(wait_ns, self._held[0][0] - now)
            for dg in self.inner.recv(max(0, wait_ns) / _NS_PER_S):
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
            timeout_s = remaining / _NS_PER_S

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


class SimulatedLink:
    """The same link model, sampled in simulated time for lockstep runs: no sockets, no thread.

    Each call is one datagram through one direction; the answer is its delay in seconds, or
    None if the model loses it (loss, burst, blackout). Blackout and spike windows count from
    `origin_s` on the caller's (sim) clock. Same seed and same call sequence, same answers.
    """

    def __init__(self, faults: LinkFaults, origin_s: float = 0.0) -> None:
        self.faults = faults
        self.origin_s = origin_s
        self.counters = LinkCounters()
        self._up = _Direction(faults.uplink, faults.seed, 1, self.counters.uplink)
        self._down = _Direction(faults.downlink, faults.seed, 2, self.counters.downlink)

    def _in(self, t_s: float, start: float, length: float) -> bool:
        return self.origin_s + start <= t_s < self.origin_s + start + length

    def _blacked_out(self, t_s: float) -> bool:
        return any(self._in(t_s, start, length) for start, length in self.faults.blackouts_s)

    def _delay(self, direction: _Direction, t_s: float, extra_s: float = 0.0) -> float | None:
        t_ns = round(t_s * _NS_PER_S)
        copies = direction.admit(b"", t_ns, self._blacked_out(t_s), round(extra_s * _NS_PER_S))
        if not copies:
            return None
        return (copies[0][0] - t_ns) / _NS_PER_S  # a duplicate changes nothing in lockstep

    def uplink_delay_s(self, t_s: float) -> float | None:
        return self._delay(self._up, t_s)

    def downlink_delay_s(self, t_s: float) -> float | None:
        extra_ms = sum(e for s, n, e in self.faults.spikes_s if self._in(t_s, s, n))
        return self._delay(self._down, t_s, extra_ms / 1000.0)

    def expected_delays_s(self) -> tuple[float, float]:
        """(uplink, downlink) mean delays, for an edge that expects them."""
        return self.faults.uplink.delay_ms / 1000.0, self.faults.downlink.delay_ms / 1000.0
