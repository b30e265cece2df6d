"""Helpers for tests that run the real vehicle and edge processes on loopback."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

PY = [sys.executable, "-m", "edgempc.cli"]


def write_mission(path: Path, **keys) -> str:
    lines = [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"' for k, v in keys.items()]
    path.write_text("\n".join(lines).replace("True", "true").replace("False", "false") + "\n")
    return str(path)


def wait_for_line(path: Path, pattern: str, timeout_s: float = 60.0) -> None:
    """Until a line of the (growing) file matches: an event in a child's log, not a sleep."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and re.search(pattern, path.read_text(errors="replace")):
            return
        time.sleep(0.02)
    raise TimeoutError(f"{path.name}: no line matching {pattern!r} within {timeout_s} s")


class Pair:
    """An edge and a vehicle process on a free UDP port, both logging into `out`."""

    def __init__(self, out: Path, mission: str, edge_args=(), vehicle_args=()) -> None:
        from edgempc.fly import free_udp_port

        port = free_udp_port()
        self.port = port  # the edge's (udpin)
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.edge = subprocess.Popen(
            [*PY, "edge", "--connect", f"udpin:127.0.0.1:{port}", "--out", str(out)]
            + ["--mission", mission, *edge_args],
            stdout=subprocess.DEVNULL,
            stderr=(out / "edge.log").open("w"),
        )
        time.sleep(0.3)
        self.vehicle_log = out / "vehicle.log"
        self.vehicle = subprocess.Popen(
            [*PY, "vehicle", "--connect", f"udpout:127.0.0.1:{port}", "--out", str(out)]
            + list(vehicle_args),
            stdout=subprocess.DEVNULL,
            stderr=self.vehicle_log.open("w"),
        )

    def vehicle_port(self, timeout_s: float = 10.0) -> int:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = re.search(r"local UDP port (\d+)", self.vehicle_log.read_text())
            if m:
                return int(m.group(1))
            time.sleep(0.05)
        raise TimeoutError("the vehicle did not report its port")

    def wait_edge(self, timeout_s: float = 180.0) -> int:
        return self.edge.wait(timeout_s)

    def stop_vehicle(self) -> int:
        import signal

        self.vehicle.send_signal(signal.SIGINT)
        return self.vehicle.wait(15)
