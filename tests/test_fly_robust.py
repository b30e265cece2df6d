"""`edgempc fly` outside the happy path: a full disk under --out, a child killed mid-flight.

Real processes over UDP on loopback, real time; each mission is a few seconds. "Mid-flight" is
the edge's own "hover" line on fly's stderr (the vehicle is in the air), never a fixed sleep.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from edgempc.cli import EXIT_OUTPUT, EXIT_PROCESS
from runlog.reader import read_log
from tests.closed_loop_util import write_mission
from tests.full_disk import small_tmpfs

pytestmark = pytest.mark.realtime
HOLD_TIMEOUT_S = 1.0  # a short onboard hold, so that a dead edge's landing takes seconds


@pytest.fixture
def mission(tmp_path):
    return write_mission(
        tmp_path / "m.toml", name="short", kind="circle", takeoff_s=2.0, hover_s=1.0,
        duration_s=2.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


class Fly:
    """`edgempc fly` with its stderr read line by line, each line stamped on arrival
    (CLOCK_MONOTONIC of this process)."""

    def __init__(self, out: Path, mission: str, *args: str) -> None:
        cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), "--mission"]
        self.proc = subprocess.Popen(
            [*cmd, mission, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.lines: list[tuple[float, str]] = []
        self._new: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.stdout = ""

    def _read(self) -> None:
        for line in self.proc.stderr:
            self._new.put((time.monotonic(), line.rstrip("\n")))
        self._new.put(None)

    def wait_line(self, pattern: str, timeout_s: float = 60.0) -> tuple[float, re.Match]:
        """The first line (from now on) matching pattern, and when it came."""
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            try:
                item = self._new.get(timeout=left)
            except queue.Empty:
                break
            if item is None:
                break
            self.lines.append(item)
            m = re.search(pattern, item[1])
            if m:
                return item[0], m
        raise AssertionError(f"no line matching {pattern!r}:\n{self.text[-3000:]}")

    def finish(self, timeout_s: float = 60.0) -> tuple[int, float]:
        """Exit code, and when fly exited."""
        self.proc.wait(timeout_s)  # not communicate(): that would read stderr too
        t_exit = time.monotonic()
        self.stdout = self.proc.stdout.read()
        while (item := self._new.get(timeout=5)) is not None:
            self.lines.append(item)
        return self.proc.returncode, t_exit

    @property
    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def pids(self) -> dict[str, int]:
        _, m = self.wait_line(r"vehicle pid (\d+), edge pid (\d+)")
        return {"vehicle": int(m.group(1)), "edge": int(m.group(2))}


@pytest.mark.parametrize("lockstep", [False, True], ids=["realtime", "lockstep"])
def test_a_full_disk_cuts_the_logs_not_the_flight(tmp_path, mission, lockstep):
    """--out on a 1 MB tmpfs, 700 kB of it taken: both logs fill the rest within seconds.
    The flight goes on to its landing (no process dies), each log says where it stopped, fly
    says in one line what it could and could not write and exits 4 (EXIT_OUTPUT); nothing
    half-written is left (no 0-byte file), and the logs read back up to their cut."""
    with small_tmpfs(tmp_path / "full", "1m") as full:
        (full / "filler").write_bytes(os.urandom(700_000))
        out = full / "run"
        fly = Fly(out, mission, *(["--lockstep"] if lockstep else []))
        rc, _ = fly.finish(timeout_s=120)
        err = fly.text
        assert rc == EXIT_OUTPUT, err[-3000:]
        assert re.search(
            r"^vehicle\.mcap: disk full after \d+\.\d s of log, logging stopped, flight continues$",
            err,
            re.M,
        ), err[-3000:]
        assert "edge.mcap: disk full after" in err
        assert "edge: landed and disarmed" in err  # the mission was flown to its end
        assert "process exited with" not in err  # neither child died
        verdict = [line for line in err.splitlines() if "the disk is full" in line]
        assert len(verdict) == 1 and "not written:" in verdict[0], err[-3000:]
        assert "logs cut short: vehicle.mcap, edge.mcap" in verdict[0]
        files = {p.name: p.stat().st_size for p in out.iterdir()}
        assert all(size > 0 for name, size in files.items() if name != "vehicle.log"), files
        assert not [name for name in files if name.endswith(".tmp")], files
        vehicle = read_log(out / "vehicle.mcap")
        assert vehicle.truncated and len(vehicle.topic("/vehicle/truth")) > 50
        # `edgempc report` on the same full disk: one line naming the files, exit 4, no trace.
        rep = subprocess.run(
            [sys.executable, "-m", "edgempc.cli", "report", str(out)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert rep.returncode == EXIT_OUTPUT, rep.stderr[-3000:]
        # One line on what could not be written, beside the reader's notes of the cut logs.
        lines = [x for x in rep.stderr.strip().splitlines() if "is truncated" not in x]
        assert len(lines) == 1 and "could not write summary.json" in lines[0], rep.stderr
        assert "Traceback" not in rep.stderr
        assert not (out / "summary.json").exists()


@pytest.mark.timing
def test_a_vehicle_killed_mid_flight_ends_fly_at_once_naming_it(tmp_path, mission):
    fly = Fly(tmp_path / "run", mission)
    pids = fly.pids()
    fly.wait_line(r"^edge: t=\s*[\d.]+ s\s+hover")
    os.kill(pids["vehicle"], signal.SIGKILL)
    t_kill = time.monotonic()
    t_said, _ = fly.wait_line(r"the vehicle process exited with code -9 \(SIGKILL\) at t=")
    rc, t_exit = fly.finish()
    assert rc == EXIT_PROCESS, fly.text[-3000:]
    assert t_said - t_kill < 2.0
    assert t_exit - t_kill < 6.0  # the report included
    assert (tmp_path / "run" / "summary.json").exists()  # from what the logs hold


def test_an_edge_killed_mid_flight_is_landed_by_the_vehicles_failsafe(tmp_path, mission):
    fs = tmp_path / "failsafe.toml"
    fs.write_text(f"hold_timeout_s = {HOLD_TIMEOUT_S}\n")
    out = tmp_path / "run"
    fly = Fly(out, mission, "--failsafe-config", str(fs))
    pids = fly.pids()
    fly.wait_line(r"^edge: t=\s*[\d.]+ s\s+hover")
    os.kill(pids["edge"], signal.SIGKILL)
    t_kill = time.monotonic()
    t_said, _ = fly.wait_line(r"the edge process exited with code -9 \(SIGKILL\) at t=")
    assert t_said - t_kill < 2.0
    fly.wait_line(
        r"the vehicle's failsafe landed and disarmed it \(EDGE->RIDE_THROUGH, RIDE_THROUGH->HOLD"
    )
    rc, t_exit = fly.finish()
    assert rc == EXIT_PROCESS, fly.text[-3000:]
    vehicle = read_log(out / "vehicle.mcap")
    assert not vehicle.truncated  # the vehicle was not stopped: it closed its own log
    chain = [(m["from"], m["to"], m["t_vehicle_s"]) for m in vehicle.topic("/vehicle/failsafe")]
    assert [c[:2] for c in chain[-5:]] == [
        ("EDGE", "RIDE_THROUGH"),  # the edge's last plan flown, then HOLD
        ("RIDE_THROUGH", "HOLD"),
        ("HOLD", "LAND"),
        ("LAND", "LANDED"),
        ("LANDED", "DISARMED"),
    ], chain
    assert chain[-3][2] - chain[-4][2] == pytest.approx(HOLD_TIMEOUT_S, abs=0.01)
    assert vehicle.topic("/vehicle/truth")[-1]["landed"] is True
    summary = json.loads((out / "summary.json").read_text())  # the report, from the logs
    assert summary["logs_truncated"] == {"vehicle": False, "edge": True}
