"""Lockstep in one process (edgempc.inprocess): a flight with no socket, no child process and
no thread doing its work, through the real MAVLink codec; and the same flight, bit for bit, as
the two-process lockstep of the same seed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from edge_controller.handshake import Handshake
from edgempc.inprocess import fly_in_process
from edgempc.report import tracking
from edgempc.run_settings import resolve
from runlog.reader import read_log
from tests.closed_loop_util import write_mission

PY = [sys.executable, "-m", "edgempc.cli"]
HARD = ["--uplink-delay-ms", "20", "--uplink-jitter-ms", "5", "--downlink-delay-ms", "30"]
HARD += ["--uplink-loss", "0.1", "--sensor-noise", "on", "--seed", "11"]
# Stamped on a wall clock: differ between any two runs.
WALL_FIELDS = {"solve_ms", "d2_ms", "t_state_rx_ns", "t_send_ns", "prev_step_ms", "_log_ns"}
WALL_FIELDS |= {"_publish_ns", "t_rx_mono_ns"}


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    return write_mission(
        tmp_path_factory.mktemp("m") / "m.toml", name="ip", kind="circle", duration_s=4.0,
        takeoff_s=2.0, hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


def test_a_flight_in_one_process_opens_no_socket_and_tracks(tmp_path, mission):
    """Fast tier: conftest refuses sockets and child processes here, so the flight opens none."""
    settings = resolve(lockstep=True, mission=mission, seed=3)
    flight = fly_in_process(settings, tmp_path)
    assert flight.code == 0 and flight.result.completed, flight.result.reason
    assert flight.log_errors == [] and flight.vehicle_log_error is None
    vehicle, edge = read_log(tmp_path / "vehicle.mcap"), read_log(tmp_path / "edge.mcap")
    assert edge.metadata["run"]["connect"] == "inprocess"
    track, _ = tracking(vehicle, edge)
    assert track["samples"] > 100
    assert track["max_m"] <= 0.25 and track["rms_m"] <= 0.10, track
    # Every message went through the codec both ways: the vehicle decoded the edge's commands.
    counters = vehicle.topic("/vehicle/counters")[-1]
    assert counters["messages"] >= flight.result.commands_sent > 200


def test_the_take_off_is_from_the_state_at_arming_whatever_came_with_the_ack(
    tmp_path, mission, monkeypatch
):
    """In two processes the vehicle's first period's state can come in the same read as the
    arming ACK (a loaded machine): the flight is the one that reads the ACK alone. Here the
    edge reads on after its ACK until that state is in, and flies the same commands."""
    settings = resolve(lockstep=True, mission=mission, seed=3, sensor_noise=True)
    plain = fly_in_process(settings, tmp_path / "plain")
    arm = Handshake.arm_and_offboard
    seen: list[int] = []

    def arm_and_read_on(self):
        arm(self)
        for _ in range(100):  # one process: each pump is the vehicle's turn, its first period
            if self.inbox.measurement.time_boot_ms > 0:
                break
            self.inbox.pump(0.0)
        seen.append(self.inbox.measurement.time_boot_ms)

    monkeypatch.setattr(Handshake, "arm_and_offboard", arm_and_read_on)
    raced = fly_in_process(settings, tmp_path / "raced")
    assert plain.result.completed and raced.result.completed and seen and seen[0] > 0
    assert raced.result.t0_vehicle_s == plain.result.t0_vehicle_s == 0.0
    commands = [_records(read_log(tmp_path / d / "edge.mcap"), "/edge/command") for d in
                ("plain", "raced")]  # fmt: skip
    assert len(commands[0]) > 200 and commands[0] == commands[1]


def _fly(out: Path, mission: str, processes: str) -> dict:
    cmd = [*PY, "fly", "--lockstep", "--lockstep-processes", processes, "--out", str(out)]
    proc = subprocess.run(
        [*cmd, "--mission", mission, *HARD], capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


def _records(log, topic: str) -> list[str]:
    return [
        json.dumps({k: v for k, v in m.items() if k not in WALL_FIELDS}, sort_keys=True)
        for m in log.topic(topic)
    ]


@pytest.mark.realtime
def test_one_process_and_two_fly_the_same_flight_bit_for_bit(tmp_path, mission):
    one, two = tmp_path / "one", tmp_path / "two"
    s1, s2 = _fly(one, mission, "one"), _fly(two, mission, "two")
    assert s1["completed"] and s2["completed"]
    settings = json.loads((one / "settings.json").read_text())
    assert settings["lockstep"]["processes"] == "one"
    v1, v2 = read_log(one / "vehicle.mcap"), read_log(two / "vehicle.mcap")
    assert v1.metadata["run"]["connect"] == "inprocess"
    truth = _records(v1, "/vehicle/truth")
    assert len(truth) > 500 and truth == _records(v2, "/vehicle/truth")
    e1, e2 = read_log(one / "edge.mcap"), read_log(two / "edge.mcap")
    commands = _records(e1, "/edge/command")
    assert len(commands) > 200 and commands == _records(e2, "/edge/command")
