"""Latency truth over real UDP: injected delays measured back, the paper's interval, and logs
that survive SIGKILL and close cleanly on Ctrl-C."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from edgempc import figures
from edgempc.report import summarise
from runlog.reader import read_log
from tests.closed_loop_util import wait_for_line

pytestmark = [pytest.mark.realtime, pytest.mark.timing]

SHORT = """name = "short"
kind = "circle"
duration_s = 2.0
takeoff_s = 2.0
hover_s = 1.0
brake_s = 0.5
land_speed_mps = 0.8
"""


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    p = tmp_path_factory.mktemp("mission") / "short.toml"
    p.write_text(SHORT)
    return str(p)


def fly(out, mission, *args):
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), "--mission", mission]
    proc = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "summary.json").read_text())


def test_injected_delays_are_measured_back(tmp_path, mission):
    s = fly(
        tmp_path / "run", mission,
        "--uplink-delay-ms", "20", "--uplink-jitter-ms", "5", "--downlink-delay-ms", "30",
    )  # fmt: skip
    lat, trip = s["latency_ms"], s["d1_parts_ms"]["transit"]
    # The injected delay is in d1's trip; the vehicle's lateness in sending (its loop on a
    # loaded host) comes on top, and is reported apart.
    assert trip["median"] == pytest.approx(20.0, abs=1.0)
    assert lat["d1"]["median"] >= trip["median"]
    assert lat["d_down"]["median"] == pytest.approx(30.0, abs=1.0)
    # Jitter is uniform +-5 ms: the spread shows in d1 and not in d_down.
    assert trip["p75"] - trip["p25"] > 3.0 and lat["d_down"]["p75"] - lat["d_down"]["p25"] < 1.0
    assert s["latency_identity_max_error_ms"] < 1.0
    assert lat["L_total"]["median"] > 50.0
    # Stepped on each arriving state: the loop is the link's delays and a step, no wait for a
    # tick (half a period, 10 ms, on average). `python -m bench.latency` holds L_total itself
    # to 20 + 30 + 2 ms; here the margin is for a loaded host's slower step.
    assert s["schedule"] == "state"
    assert lat["d2"]["median"] < 5.0
    assert lat["L_total"]["median"] < 20.0 + 30.0 + 5.0
    assert s["completed"]


def test_the_fallback_step_keeps_the_commands_coming_through_uplink_loss(tmp_path, mission):
    """30 % of the states lost: the step runs on a fallback tick for each (counted), so the
    command stream keeps its period and the vehicle's failsafe never holds. Stepping only on
    states that arrive, three in ten intervals between commands would be two periods or more."""
    s = fly(tmp_path / "run", mission, "--uplink-loss", "0.3", "--seed", "4")
    assert s["completed"], s["reason"]
    assert s["schedule"] == "state"
    assert 0.2 * s["commands"] < s["fallback_steps"] < 0.4 * s["commands"]
    # Each fallback step's record says so (a fleet's deadlines count only steps on a state).
    commands = read_log(tmp_path / "run" / "edge.mcap").topic("/edge/command")
    assert sum(1 for c in commands if c.get("fallback")) == s["fallback_steps"]
    assert not [t for t in s["failsafe"]["transitions"] if t["to"] == "HOLD"]
    interval = s["latency_ms"]["inter_command"]
    assert interval["median"] < 1.25 * 20.0 and interval["p75"] < 1.5 * 20.0, interval


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory, mission):
    out = tmp_path_factory.mktemp("clean") / "run"
    return out, fly(out, mission)


def test_clean_link_adds_under_a_millisecond_to_d1(clean_run):
    _, s = clean_run
    parts = s["d1_parts_ms"]
    assert parts["vehicle"]["n"] == s["latency_ms"]["d1"]["n"] > 0
    # The trip itself: loopback adds well under a millisecond.
    assert parts["transit"]["median"] < 1.0, parts
    # The rest of d1 is how late the vehicle's real-time loop sends a state, a property of the
    # host's load (1.4 ms median seen on a CI run, 0.2-0.4 ms here). Two physics steps would
    # mean a state waits for a later tick, not a slow one.
    assert s["latency_ms"]["d1"]["median"] < 2 * 2.5, parts
    assert s["latency_ms"]["d_down"]["median"] < 1.0
    # State to command applied: a step and two trips, no tick's wait (up to a period, 20 ms).
    assert s["latency_ms"]["L_total"]["median"] < 5.0
    assert s["clock"]["source"] == "shared_monotonic"
    assert abs(s["clock"]["timesync_error_ms"]) < 1.0  # a clean loopback link is symmetric
    assert (clean_run[0] / "latency.csv").read_text().startswith("row,inter_command,d1")


def test_figures_hold_the_logged_data(clean_run):
    out, _ = clean_run
    _, series = summarise(out)
    figs = figures.build(series)
    m = series["in_traj"]
    ax3d = figs["trajectory_3d.png"].axes[0]
    ref_line, actual_line = ax3d.lines[0], ax3d.lines[1]
    np.testing.assert_allclose(np.array(actual_line.get_data_3d()).T, series["pos_m"][m])
    np.testing.assert_allclose(np.array(ref_line.get_data_3d()).T, series["ref_m"][m])
    err_ax = figs["axes_and_error.png"].axes[1]  # x error
    np.testing.assert_allclose(
        err_ax.lines[0].get_ydata(), series["pos_m"][m, 0] - series["ref_m"][m, 0]
    )
    lat = series["latency"]
    hist_ax = figs["latency_distribution.png"].axes[1]  # L_total
    assert sum(p.get_height() for p in hist_ax.patches) == lat.L_total.size
    step_ax = figs["latency_per_step.png"].axes[0]
    np.testing.assert_allclose(step_ax.lines[0].get_ydata(), lat.L_total)


# 40 and 100 Hz are flown by test_sweep_prints_both_tables, which checks their intervals too.
@pytest.mark.parametrize("rate_hz", [20, 60])
def test_inter_command_interval_is_the_period(tmp_path, mission, rate_hz):
    s = fly(tmp_path / "run", mission, "--rate", str(rate_hz), "--horizon", "20")
    assert s["latency_ms"]["inter_command"]["median"] == pytest.approx(1000.0 / rate_hz, rel=0.02)
    # The vehicle streams its state at the control rate, as the edge asked (its default is
    # 50 Hz): every step but the odd late one runs on a state of its own.
    assert s["schedule"] == "state" and s["fallback_steps"] < 0.05 * s["commands"]


def _start_pair(tmp_path, mission):
    from edgempc.fly import free_udp_port

    port = free_udp_port()
    py = [sys.executable, "-m", "edgempc.cli"]
    edge = subprocess.Popen(
        [
            *py,
            "edge",
            "--connect",
            f"udpin:127.0.0.1:{port}",
            "--out",
            str(tmp_path),
            "--mission",
            mission,
        ],
        stderr=subprocess.DEVNULL,
    )
    time.sleep(0.3)
    vehicle = subprocess.Popen(
        [*py, "vehicle", "--connect", f"udpout:127.0.0.1:{port}", "--out", str(tmp_path)],
        stderr=subprocess.DEVNULL,
    )
    return edge, vehicle


def test_sigkill_mid_flight_loses_at_most_the_last_second(tmp_path, mission):
    edge, vehicle = _start_pair(tmp_path, mission)
    time.sleep(6.0)  # warm-up, take-off, hover: mid-flight
    t_kill = time.monotonic_ns()
    for p in (edge, vehicle):
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    v, e = read_log(tmp_path / "vehicle.mcap"), read_log(tmp_path / "edge.mcap")
    assert v.truncated and e.truncated
    boot_ns = v.topic("/vehicle/clock")[0]["boot_mono_ns"]
    t_kill_vehicle_s = (t_kill - boot_ns) / 1e9
    assert v.topic("/vehicle/truth")[-1]["t_vehicle_s"] >= t_kill_vehicle_s - 1.0
    assert e.topic("/edge/command")[-1]["t_send_ns"] >= t_kill - 1_000_000_000
    assert "controller_config" in e.metadata and "vehicle_config" in v.metadata


def test_ctrl_c_closes_both_logs_cleanly(tmp_path, mission):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), "--mission", mission]
    log = tmp_path / "fly.log"
    with log.open("w") as stderr:
        # SIGINT as a terminal leaves it: a shell's background job inherits it ignored, and
        # Python then keeps ignoring it (the vehicle and the edge set their own handlers).
        proc = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )  # fmt: skip
        # Mid-flight: on the trajectory, some 150 commands in (take-off and hover flown).
        wait_for_line(log, r"edge: t=.* trajectory")
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
        proc.wait(timeout=60)
    err = log.read_text()
    assert proc.returncode == 130, err[-2000:]
    v, e = read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")
    assert not v.truncated and not e.truncated
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is False and s["reason"] == "stopped by signal"
    assert len(e.topic("/edge/command")) > 100
