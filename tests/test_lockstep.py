"""Lockstep: the same seed gives the same flight, bit for bit, with noise, jitter and loss on;
replay --refly reproduces a lockstep run's trajectory, and shows a changed config's effect."""

import json
import subprocess
import sys

import pytest

from runlog.reader import read_log
from tests.closed_loop_util import write_mission

pytestmark = pytest.mark.realtime
PY = [sys.executable, "-m", "edgempc.cli"]
HARD = ["--uplink-delay-ms", "20", "--uplink-jitter-ms", "5", "--downlink-delay-ms", "30"]
HARD += ["--uplink-loss", "0.1", "--sensor-noise", "on", "--seed", "11"]


def lockstep(out, mission, *extra):
    cmd = [*PY, "fly", "--lockstep", "--out", str(out), "--mission", mission, *HARD, *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    return write_mission(
        tmp_path_factory.mktemp("m") / "m.toml", name="ls", kind="circle", duration_s=6.0,
        takeoff_s=2.0, hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


@pytest.fixture(scope="module")
def first(tmp_path_factory, mission):
    out = tmp_path_factory.mktemp("ls") / "a"
    return out, lockstep(out, mission)


def payloads(log, topic, keys):
    return [tuple(json.dumps(m[k]) for k in keys) for m in log.topic(topic)]


def test_same_seed_same_flight_bit_for_bit(first, mission, tmp_path):
    a, sa = first
    sb = lockstep(tmp_path / "b", mission)
    assert sa["lockstep"] and sa["completed"] and sb["completed"]
    va, vb = read_log(a / "vehicle.mcap"), read_log(tmp_path / "b" / "vehicle.mcap")
    keys = ("t_vehicle_s", "pos_ned_m", "vel_ned_mps", "q_ned", "thrust_norm", "mode")
    assert len(va.topic("/vehicle/truth")) > 500
    assert payloads(va, "/vehicle/truth", keys) == payloads(vb, "/vehicle/truth", keys)
    ea, eb = read_log(a / "edge.mcap"), read_log(tmp_path / "b" / "edge.mcap")
    ckeys = ("time_boot_ms", "u", "x0", "t_x0_vehicle_s")
    assert payloads(ea, "/edge/command", ckeys) == payloads(eb, "/edge/command", ckeys)
    # The loss really happened: some states never reached the edge.
    n_cmd = len(ea.topic("/edge/command"))
    assert n_cmd < 0.95 * sa["duration_s"] * 50 * (1 + 13 / sa["duration_s"])
    assert sa["latency_ms"]["L_total"]["median"] > 50.0  # 20 + 2 + 30 ms, simulated


def test_compiled_physics_flies_what_python_physics_flies(first, mission, tmp_path):
    """The compiled period integrator (the default) and the Python truth model give the same
    flight to rounding, with noise, jitter and loss on; and the compiled one did the work."""
    a, _ = first
    s = lockstep(tmp_path / "py", mission, "--lockstep-physics", "python")
    assert s["completed"]
    ta = read_log(a / "vehicle.mcap").topic("/vehicle/truth")
    tb = read_log(tmp_path / "py" / "vehicle.mcap").topic("/vehicle/truth")
    assert len(ta) == len(tb) > 500
    worst = max(
        max(abs(x - y) for x, y in zip(ma["pos_ned_m"], mb["pos_ned_m"], strict=True))
        for ma, mb in zip(ta, tb, strict=True)
    )
    assert worst <= 1e-9
    counters = read_log(a / "vehicle.mcap").topic("/vehicle/counters")[-1]
    assert counters["compiled_steps"] >= 0.8 * counters["steps"]
    py_counters = read_log(tmp_path / "py" / "vehicle.mcap").topic("/vehicle/counters")[-1]
    assert py_counters["compiled_steps"] == 0


def test_refly_reproduces_the_trajectory(first):
    a, _ = first
    proc = subprocess.run(
        [*PY, "replay", str(a), "--refly"], capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((a / "refly" / "refly.json").read_text())
    assert result["original_lockstep"] and result["trajectory_max_difference_m"] <= 1e-6


def test_refly_with_another_config_shows_the_difference(first, tmp_path):
    a, _ = first
    other = tmp_path / "c.toml"
    other.write_text("rate_hz = 50.0\n[mpc]\nq_du = [2.0, 60.0, 60.0]\n")
    out = tmp_path / "r"
    cmd = [*PY, "replay", str(a), "--refly", "--controller-config", str(other), "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((out / "refly.json").read_text())
    assert result["trajectory_max_difference_m"] > 1e-3
    assert result["original"]["rms_m"] != result["refly"]["rms_m"]
    assert "| rms_m |" in (out / "refly.md").read_text()


def test_lockstep_refuses_a_rate_that_does_not_divide_the_physics_rate(tmp_path, mission):
    proc = subprocess.run(
        [*PY, "fly", "--lockstep", "--rate", "70", "--mission", mission, "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2 and "whole multiple of the control rate (70 Hz)" in proc.stderr
