"""MAVProxy, scripted as a user would (commands on its standard input, no console, no map),
against the vehicle process: it detects a PX4, reads the mode, fetches the parameters without
waiting out FTP (the vehicle NAKs FTP at once), lists the mission, arms, takes off and lands
(switching to AUTO.LAND).

Each command is sent when the line answering the previous one has appeared in MAVProxy's output
(an event, not a sleep); the whole script must finish well inside the deadline.
"""

from __future__ import annotations

import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parents[1]
MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
MODULES = "link,param,ftp,wp,fence,rally,mode,arm,cmdlong,misc"

if not Path(MAVPROXY).exists():
    pytest.skip("MAVProxy not installed (pip install -e '.[test]')", allow_module_level=True)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Console:
    """MAVProxy's standard input and output, read line by line on a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.lines = proc, queue.Queue()
        self.seen: list[tuple[float, str]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self.lines.put(line.rstrip())

    def send(self, command: str) -> float:
        self.proc.stdin.write(command + "\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]
        return time.monotonic()

    def expect(self, text: str | tuple[str, ...], timeout_s: float) -> float:
        """Until a line containing `text` (or one of several); the time it came (monotonic)."""
        texts = (text,) if isinstance(text, str) else text
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append((time.monotonic(), line))
            if any(t in line for t in texts):
                return time.monotonic()
        tail = "\n".join(line for _, line in self.seen[-15:])
        raise AssertionError(f"MAVProxy never said {text!r} in {timeout_s} s; last lines:\n{tail}")


def test_mavproxy_scripted_detects_fetches_lists_arms_takes_off_and_lands(tmp_path):
    port = free_udp_port()
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "edgempc.cli", "vehicle", "--connect", f"udpout:127.0.0.1:{port}"],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "vehicle.log").open("w"),
    )  # fmt: skip
    proxy = subprocess.Popen(
        [sys.executable, MAVPROXY, "--master", f"udpin:127.0.0.1:{port}", "--source-system",
         "255", "--source-component", "230", "--nowait", "--default-modules", MODULES,
         "--state-basedir", str(tmp_path)],
        cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    con = Console(proxy)
    try:
        con.expect("Detected vehicle 1:1", 15)
        con.expect("Mode POSCTL", 5)
        t_fetch = con.send("param fetch")
        t_params = con.expect("Received 16 parameters", 10)
        con.send("wp list")
        con.expect("Requesting 0 waypoints", 5)
        con.send("arm throttle")
        con.expect("COMPONENT_ARM_DISARM: ACCEPTED", 5)
        con.send("takeoff 1.5")
        con.expect("NAV_TAKEOFF: ACCEPTED", 5)
        # MAVProxy says the new mode, or (when another line races it) only shows it in its
        # prompt: seen in CI, "TAKEOFF> fence present" and no "Mode TAKEOFF" line.
        con.expect(("Mode TAKEOFF", "TAKEOFF>"), 5)
        con.expect("Takeoff complete", 10)
        # MAVProxy's `mode NAME` hands pymavlink PX4's (base, main, sub) tuple as one number
        # and fails with any PX4; its generic command sends the same DO_SET_MODE PX4 expects.
        con.send("long DO_SET_MODE 1 4 6")  # custom mode: AUTO (4) . LAND (6)
        con.expect("Mode LAND", 5)
        con.expect("Landed, disarmed", 15)
        con.send("exit")
    finally:
        proxy.kill()
        proxy.wait(5)
        vehicle.terminate()
        vehicle.wait(5)
    # FTP refused at once: the fetch falls back to the parameter protocol with no time-out.
    print(f"param fetch took {t_params - t_fetch:.2f} s")
    assert t_params - t_fetch < 3.0
