"""Several logs written by their owner's own loop, in turn: a fleet's edge and vehicle
processes write their K logs between looks at their sockets (`McapLog.write_some`)."""

from __future__ import annotations

import time

# How long a loop that writes its logs itself (a fleet's, between looks at its sockets) writes
# them at a time: a datagram that comes meanwhile waits at most this and a message, and each
# look at the sockets costs the loop a turn (a system call, its due list), s.
LOG_TURN_S = 0.0002


class LogTurns:
    """Several logs written by their owner's loop, in turn (`McapLog.write_some`): no log
    always first."""

    def __init__(self, logs) -> None:
        self._logs = list({id(log): log for log in logs}.values())  # each once
        self._next = 0

    def write(self, until_s: float) -> bool:
        """Queued messages (and due flushes), the next log's first, until time.monotonic()
        reaches `until_s` (one message at least); False if no log had any."""
        logs, wrote = self._logs, False
        for _ in range(len(logs)):
            log = logs[self._next]
            self._next = (self._next + 1) % len(logs)
            wrote = log.write_some(until_s) or wrote
            if wrote and time.monotonic() >= until_s:
                break
        return wrote
