"""Issue 12's "done when" for the link: a stranger floods the edge's port mid-circle, and the
flight does not notice; and a signing-key mismatch is named instead of looking like silence."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edgempc.fly import free_udp_port
from edgempc.report import summarise
from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import MAV_CMD_COMPONENT_ARM_DISARM, CommandLong
from mavlink_bridge.signing import SigningKey, write_key
from runlog.reader import read_log
from tests.closed_loop_util import Pair, write_mission

pytestmark = [pytest.mark.realtime, pytest.mark.timing]
FLOOD_HZ, FLOOD_S = 2000, 2.0
TAKEOFF_S, HOVER_S = 2.0, 1.0
FLOOD_AT_S = 1.0  # into the circle, mission time


def wait_for_line(path, text: str, proc: subprocess.Popen, timeout_s: float) -> float:
    """CLOCK_MONOTONIC time (s) at which `text` was first seen in the log at `path`."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if text in path.read_text():
            return time.monotonic()
        assert proc.poll() is None, path.read_text()[-2000:]
        time.sleep(0.02)
    raise TimeoutError(f"{text!r} not in {path} after {timeout_s} s")


def flood(port: int, rate_hz: float, seconds: float) -> int:
    """20-byte random datagrams to `port` from a socket of our own, paced; returns the count."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent, t0 = 0, time.monotonic()
    try:
        while (elapsed := time.monotonic() - t0) < seconds:
            while sent < rate_hz * elapsed:
                sock.sendto(os.urandom(20), ("127.0.0.1", port))
                sent += 1
            time.sleep(0.001)
    finally:
        sock.close()
    return sent


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_flood_from_a_stranger_mid_circle_changes_nothing(tmp_path, signed):
    mission = write_mission(
        tmp_path / "circle.toml", name="circle", kind="circle", takeoff_s=TAKEOFF_S,
        hover_s=HOVER_S, duration_s=5.0, ramp_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    args = ["--horizon", "40", "--rate", "50"]
    key_args = []
    if signed:
        write_key(tmp_path / "key")
        key_args = ["--signing-key", str(tmp_path / "key")]
    pair = Pair(tmp_path / "run", mission, edge_args=args + key_args, vehicle_args=key_args)
    edge_log = tmp_path / "run" / "edge.log"
    t_armed = wait_for_line(edge_log, "armed; taking off", pair.edge, 60.0)
    time.sleep(max(0.0, t_armed + TAKEOFF_S + HOVER_S + FLOOD_AT_S - time.monotonic()))
    t_flood_mono_ns = time.monotonic_ns()
    sent = flood(pair.port, FLOOD_HZ, FLOOD_S)
    assert pair.wait_edge(90) == 0, edge_log.read_text()[-2000:]
    assert pair.stop_vehicle() == 0

    out = tmp_path / "run"
    s, _ = summarise(out)
    v, e = read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")
    result = e.topic("/edge/result")[-1]
    # Every stranger's datagram was dropped by the edge, none taken for the vehicle.
    assert sent >= 0.99 * FLOOD_HZ * FLOOD_S
    assert result["foreign_datagrams"] == sent and result["peer_switches"] == 0
    # No command lost while flooded (+ 0.3 s): each state the edge answered was flown.
    boot_ns = v.topic("/vehicle/clock")[0]["boot_mono_ns"]
    w0 = (t_flood_mono_ns - boot_ns) / 1e9
    w1 = w0 + FLOOD_S + 0.3
    # (A stamp may be answered twice: the edge ticks on its own clock, on the latest state.)
    sent_in_window = [
        c["time_boot_ms"] for c in e.topic("/edge/command") if w0 <= c["time_boot_ms"] / 1000 <= w1
    ]
    applied = {c["state_stamp_ms"] for c in v.topic("/vehicle/command")}
    assert len(sent_in_window) >= 0.95 * 50 * (w1 - w0)  # the loop kept its rate
    assert set(sent_in_window) <= applied, sorted(set(sent_in_window) - applied)[:10]
    # No HOLD, and the circle tracked as on a clean link (tests/test_closed_loop.py's bound).
    assert not any(t["to"] == "HOLD" for t in s["failsafe"]["transitions"]), s["failsafe"]
    assert s["completed"] is True, s["reason"]
    assert s["tracking"]["max_m"] <= 0.25 and s["tracking"]["rms_m"] <= 0.10, s["tracking"]
    # The flood really hit the trajectory phase.
    phases = {c["phase"] for c in e.topic("/edge/command") if w0 <= c["time_boot_ms"] / 1000 <= w1}
    assert phases == {"trajectory"}, phases
    truth = v.topic("/vehicle/truth")
    t = np.array([m["t_vehicle_s"] for m in truth])
    assert ((t >= w0) & (t <= w1)).sum() > 100


def test_different_keys_the_edge_names_the_mismatch(tmp_path):
    write_key(tmp_path / "edge.key")
    write_key(tmp_path / "vehicle.key")
    mission = write_mission(tmp_path / "hover.toml", name="hover", kind="hover", duration_s=1.0)
    # The shipped controller settings, but giving up on the vehicle after 3 s instead of 20 s.
    controller = tmp_path / "controller.toml"
    controller.write_text(
        "heartbeat_timeout_s = 3.0\n" + Path("configs/controller.toml").read_text()
    )
    port = free_udp_port()
    py = [sys.executable, "-m", "edgempc.cli"]
    vehicle = subprocess.Popen(
        [*py, "vehicle", "--connect", f"udpout:127.0.0.1:{port}", "--max-sim-s", "30"]
        + ["--signing-key", str(tmp_path / "vehicle.key")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        edge = subprocess.run(
            [*py, "edge", "--connect", f"udpin:127.0.0.1:{port}", "--mission", mission]
            + ["--signing-key", str(tmp_path / "edge.key"), "--controller-config", str(controller)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        vehicle.terminate()
        vehicle_err = vehicle.communicate(timeout=15)[1]
    assert edge.returncode != 0
    assert "no HEARTBEAT from system 1 within 3.0 s" in edge.stderr, edge.stderr
    assert "signing mismatch: frames arrive signed with another key" in edge.stderr, edge.stderr
    # The edge never locks on to a vehicle whose frames fail the signature, so it sends it
    # nothing; the vehicle's side, when an edge's frames do arrive, is the next test.
    assert "Traceback" not in vehicle_err


def test_the_vehicle_names_a_wrong_key_once(tmp_path):
    """An edge with another key whose commands reach the vehicle: the vehicle warns, once."""
    write_key(tmp_path / "vehicle.key")
    edge = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # plays a wrong-key edge
    edge.bind(("127.0.0.1", 0))
    edge.settimeout(10.0)
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "edgempc.cli", "vehicle", "--max-sim-s", "30"]
        + ["--connect", f"udpout:127.0.0.1:{edge.getsockname()[1]}"]
        + ["--signing-key", str(tmp_path / "vehicle.key"), "--out", str(tmp_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _, vehicle_addr = edge.recvfrom(65535)  # its first telemetry tells us where it is
        wrong = MavCodec(255, 190, SigningKey(bytes(range(32))))
        arm = CommandLong(MAV_CMD_COMPONENT_ARM_DISARM, (1.0,) + (0.0,) * 6)
        for _ in range(10):
            edge.sendto(wrong.encode(arm), vehicle_addr)
            time.sleep(0.02)
        time.sleep(0.3)
    finally:
        vehicle.send_signal(signal.SIGINT)
        vehicle_err = vehicle.communicate(timeout=15)[1]
        edge.close()
    lines = [ln for ln in vehicle_err.splitlines() if "another key" in ln]
    assert len(lines) == 1, vehicle_err
    assert "refusing frames: frames arrive signed with another key" in lines[0]
    counters = read_log(tmp_path / "vehicle.mcap").topic("/vehicle/counters")[-1]
    assert counters["refused"].get("wrong_key") == 10, counters
