"""The live progress line of a flight: mission time of total, phase, tracking error, solve p99
and the vehicle's mode, rewritten in place about once a second while the trajectory is flown,
on a terminal only (a log file or a pipe gets nothing). Time is the edge's CLOCK_MONOTONIC.
"""

from __future__ import annotations

import sys
from collections import deque
from typing import TextIO

import numpy as np

# PX4's custom_mode (main mode in byte 2, AUTO's sub mode in byte 3) as PX4 names it.
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_PX4_AUTO = {2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}


def px4_mode_name(custom_mode: int | None) -> str:
    if custom_mode is None:
        return "?"
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return "AUTO." + _PX4_AUTO.get(sub, str(sub))
    return _PX4_MAIN.get(main, f"mode {main}")


def format_line(
    t_mission_s: float, total_s: float, phase: str, err_m: float, solve_p99_ms: float, mode: str
) -> str:
    return (
        f"edge: t={t_mission_s:6.1f} of {total_s:.1f} s  {phase:<10}  error {err_m:5.3f} m  "
        f"solve p99 {solve_p99_ms:5.2f} ms  vehicle {mode}"
    )


class LiveLine:
    """One line on `stream`, rewritten at most every `period_ns`, only if it is a terminal."""

    def __init__(self, stream: TextIO | None = None, period_ns: int = 1_000_000_000) -> None:
        self.stream = stream or sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = bool(isatty and isatty())
        self.period_ns = period_ns
        self._next_ns = 0
        self._solves_ms: deque[float] = deque(maxlen=400)  # the last ~10 s at 40 Hz
        self._shown = False

    def update(
        self, now_ns: int, t_mission_s: float, total_s: float, phase: str, err_m: float,
        solve_ms: float, mode: str,
    ) -> None:  # fmt: skip
        if not self.enabled:
            return
        self._solves_ms.append(solve_ms)
        if now_ns < self._next_ns:
            return
        self._next_ns = now_ns + self.period_ns
        p99 = float(np.percentile(self._solves_ms, 99))
        text = format_line(t_mission_s, total_s, phase, err_m, p99, mode)
        self.stream.write("\r" + text + "\x1b[K")  # back to the line's start, clear the rest
        self.stream.flush()
        self._shown = True

    def clear(self) -> None:
        """Erase the line (before anything else is printed on the stream); the next update
        draws it again, below what was printed."""
        if self._shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._shown = False
            self._next_ns = 0

    def end(self) -> None:
        """Leave the line as it is and go to the next."""
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False
