"""`edgempc watch`: a live table of every vehicle on the bus, from its telemetry alone.

It subscribes to `<prefix>/<vehicle>/**` and keeps, per vehicle, only the latest value of each
field it shows, so a slow terminal never backs anything up: there is no queue to fall behind.
Fields are taken from whichever topic carries them (the names are the MCAP channels' names):

| column | from |
|---|---|
| phase | `phase` (command) |
| mode | `mode` (any topic, e.g. a status or failsafe sample) |
| failsafe | failsafe topic: `to`, else `mode`, else `state` |
| pos_err_m | `pos_err_m` if sent, else the norm of `x0[:3] - x_ref0[:3]` (command) |
| d1_ms, d2_ms, L_total_ms | fields of those names (state, command, latency) |
| solve_ms | command |
| mission | the last mission verdict (`mission/reply`) |
| lost | messages missing from the per-topic `seq` counters (queue drops and network loss) |
| age_s | time since anything arrived from that vehicle |

Plain text with an ANSI home-and-clear between frames on a terminal, so no extra dependency;
`--once` prints one table after a short listening window (for scripts and tests).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from configs.loader import ConfigError
from edgempc.bus_config import BusConfig, add_tool_arguments, tool_config
from edgempc.bus_encoding import decode_sample
from edgempc.bus_session import BusError, open_session

COLUMNS = (
    ("vehicle", "vehicle", "{}"),
    ("phase", "phase", "{}"),
    ("mode", "mode", "{}"),
    ("failsafe", "failsafe", "{}"),
    ("pos_err_m", "err m", "{:.3f}"),
    ("d1_ms", "d1 ms", "{:.2f}"),
    ("d2_ms", "d2 ms", "{:.2f}"),
    ("L_total_ms", "L ms", "{:.2f}"),
    ("solve_ms", "solve ms", "{:.2f}"),
    ("mission", "mission", "{}"),
    ("msgs", "msgs", "{}"),
    ("lost", "lost", "{}"),
    ("age_s", "age s", "{:.1f}"),
)
_NUMBERS = ("pos_err_m", "d1_ms", "d2_ms", "L_total_ms", "solve_ms")


@dataclass
class _Vehicle:
    values: dict[str, Any] = field(default_factory=dict)
    last_seq: dict[str, int] = field(default_factory=dict)
    msgs: int = 0
    lost: int = 0
    t_rx_mono: float = 0.0


def _pos_err(payload: dict[str, Any]) -> float | None:
    x0, ref = payload.get("x0"), payload.get("x_ref0")
    try:
        err = math.dist([float(v) for v in x0[:3]], [float(v) for v in ref[:3]])
    except (TypeError, ValueError, IndexError):
        return None
    return err if math.isfinite(err) else None


class Watcher:
    """Keeps the latest fields per vehicle; `snapshot()` and `render()` are the headless API."""

    def __init__(
        self, cfg: BusConfig, vehicle: str = "*", session: zenoh.Session | None = None
    ) -> None:
        self.prefix = cfg.key_prefix
        self._own = session is None
        self.session = session or open_session(cfg)
        self._lock = threading.Lock()
        self._vehicles: dict[str, _Vehicle] = {}
        self.bad_samples = 0
        self._sub = self.session.declare_subscriber(f"{self.prefix}/{vehicle}/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        rest = str(sample.key_expr)[len(self.prefix) + 1 :]
        vid, _, topic = rest.partition("/")
        if not topic or topic == "mission":  # requests to the edge, not telemetry
            return
        try:
            payload, bus = decode_sample(sample.payload.to_bytes())
        except ValueError:
            self.bad_samples += 1
            return
        with self._lock:
            v = self._vehicles.setdefault(vid, _Vehicle())
            v.msgs += 1
            v.t_rx_mono = time.monotonic()
            seq = bus.get("seq")
            if isinstance(seq, int):
                last = v.last_seq.get(topic)
                if last is not None and seq > last + 1:
                    v.lost += seq - last - 1
                v.last_seq[topic] = seq  # a smaller seq: the edge restarted, count afresh
            self._update(v.values, topic, payload)

    @staticmethod
    def _update(values: dict[str, Any], topic: str, payload: dict[str, Any]) -> None:
        for key in ("phase", "mode", *_NUMBERS):
            if key in payload and payload[key] is not None:
                values[key] = payload[key]
        if topic == "command" and "pos_err_m" not in payload:
            err = _pos_err(payload)
            if err is not None:
                values["pos_err_m"] = err
        elif topic == "failsafe":
            for key in ("to", "mode", "state"):
                if payload.get(key) is not None:
                    values["failsafe"] = payload[key]
                    break
        elif topic == "mission/reply":
            if payload.get("accepted"):
                values["mission"] = payload.get("name")
            else:
                values["mission"] = "refused"

    def snapshot(self) -> list[dict[str, Any]]:
        """One row per vehicle seen, sorted by id; missing fields are None."""
        now = time.monotonic()
        rows = []
        with self._lock:
            for vid, v in sorted(self._vehicles.items()):
                row: dict[str, Any] = {name: None for name, _, _ in COLUMNS}
                row.update({k: val for k, val in v.values.items() if k in row})
                for key in _NUMBERS:
                    row[key] = finite_or_none(row[key])
                row.update(vehicle=vid, msgs=v.msgs, lost=v.lost, age_s=now - v.t_rx_mono)
                rows.append(row)
        return rows

    def close(self) -> None:
        self._sub.undeclare()
        if self._own:
            self.session.close()


def render(rows: list[dict[str, Any]]) -> str:
    """Rows as a fixed-width text table ('-' for missing values)."""
    if not rows:
        return "(no vehicle on the bus yet)"
    cells = [[title for _, title, _ in COLUMNS]]
    for row in rows:
        line = []
        for name, _, fmt in COLUMNS:
            value = row.get(name)
            line.append("-" if value is None else fmt.format(value))
        cells.append(line)
    widths = [max(len(r[i]) for r in cells) for i in range(len(COLUMNS))]
    text = ["  ".join(c.rjust(w) if i > 3 else c.ljust(w) for i, (c, w) in enumerate(
        zip(line, widths, strict=True))).rstrip() for line in cells]  # fmt: skip
    return "\n".join(text)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_tool_arguments(p)
    p.add_argument("--once", action="store_true", help="listen --seconds (default 1), print once")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--interval", type=float, default=0.5, help="refresh period, s (default 0.5)")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = tool_config(args)
        watcher = Watcher(cfg, vehicle=args.vehicle)
    except (ConfigError, BusError) as exc:
        print(f"watch: {exc}", file=sys.stderr)
        return 2
    try:
        if args.once:
            time.sleep(1.0 if args.seconds is None else max(0.0, args.seconds))
            rows = watcher.snapshot()
            print(render(rows), flush=True)
            return 0 if rows else 1
        tty = sys.stdout.isatty()
        end = None if args.seconds is None else time.monotonic() + args.seconds
        interval = max(0.05, args.interval)
        while end is None or time.monotonic() < end:
            frame = render(watcher.snapshot())
            stamp = time.strftime("%H:%M:%S")
            head = f"edgempc watch  {cfg.key_prefix}/{args.vehicle}/**  {stamp}"
            if tty:
                sys.stdout.write(f"\x1b[H\x1b[J{head}\n{frame}\n")
            else:
                sys.stdout.write(f"{head}\n{frame}\n\n")
            sys.stdout.flush()
            time.sleep(interval)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        watcher.close()


def main_watch(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="edgempc watch", description=__doc__.splitlines()[0])
    add_arguments(ap)
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main_watch())


def finite_or_none(value: Any) -> float | None:
    """A float for display, or None for missing / non-finite values."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None
