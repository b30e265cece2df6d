"""What faults a link has: the settings of the seeded fault model, per direction and for the
whole link (blackout and delay-spike windows, seed), and the command-line window parsers.

How the model applies them is `mavlink_bridge.fault_model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from configs.loader import check_range

MAX_DELAY_MS = 10_000.0
MAX_BLACKOUT_S = 86_400.0
JITTER_DISTS = ("uniform", "normal")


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
