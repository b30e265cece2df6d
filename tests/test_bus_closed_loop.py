"""The Zenoh bus beside a real flight: `record` captures it and the file replays like the
process log, `watch` shows it live, and a mission sent mid-flight is flown while a malformed
one is refused with a reason."""

import json
import signal
import socket
import subprocess
import sys
import time

import pytest

from edgempc.bus_config import load_bus_config
from edgempc.bus_query import send_mission
from edgempc.bus_session import open_session
from edgempc.replay import edge_log, resolve
from runlog.reader import read_log
from tests.closed_loop_util import write_mission

pytestmark = pytest.mark.realtime
PY = [sys.executable, "-m", "edgempc.cli"]


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_record_watch_and_steer_a_flight_over_the_bus(tmp_path):
    port = free_tcp_port()
    bus_toml = tmp_path / "bus.toml"
    bus_toml.write_text(f'enabled = true\nlisten = ["tcp/127.0.0.1:{port}"]\n')
    mission = write_mission(
        tmp_path / "m.toml", name="bus_flight", kind="circle", duration_s=14.0, takeoff_s=2.0,
        hover_s=1.0,
    )  # fmt: skip
    run = tmp_path / "run"
    fly = subprocess.Popen(
        [*PY, "fly", "--out", str(run), "--mission", mission, "--bus-config", str(bus_toml)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(3.0)  # the edge is up and listening once the NMPC has warmed up
    rec_path = tmp_path / "bus.mcap"
    record = subprocess.Popen(
        [*PY, "record", "--bus-config", str(bus_toml), "--vehicle", "vehicle1"]
        + ["--out", str(rec_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(5.0)
    watch = subprocess.run(
        [*PY, "watch", "--bus-config", str(bus_toml), "--once"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert watch.returncode == 0, watch.stderr
    row = next(line for line in watch.stdout.splitlines() if line.startswith("vehicle1"))
    assert "trajectory" in row or "hover" in row

    session = open_session(load_bus_config(bus_toml).for_tool())
    bad = send_mission(session, "vehicle1", {"name": "bad", "kind": "circle", "radius": 1.0})
    assert bad["accepted"] is False and "radius_m" in bad["reason"]
    new = {"name": "bus_circle", "kind": "circle", "radius_m": 0.8, "period_s": 10.0,
           "duration_s": 5.0, "takeoff_s": 1.0, "hover_s": 1.0}  # fmt: skip
    assert send_mission(session, "vehicle1", new) == {"accepted": True, "name": "bus_circle"}
    session.close()

    _, err = fly.communicate(timeout=120)
    assert fly.returncode == 0, err[-2000:]
    record.send_signal(signal.SIGINT)
    record.communicate(timeout=30)
    s = json.loads((run / "summary.json").read_text())
    assert s["completed"] and s["tracking"]["max_m"] <= 0.25
    assert "flying mission 'bus_circle' from the bus" in err

    # The recording holds the flight like the process log does, and replays the same way.
    rec, proc_log = read_log(rec_path), read_log(run / "edge.mcap")
    n_rec, n_log = len(rec.topic("/edge/command")), len(proc_log.topic("/edge/command"))
    assert n_rec >= 0.6 * n_log and "controller_config" in rec.metadata
    # The hover-thrust estimate (disturbance model, on by default) went out on the bus.
    est = [c["hover_thrust_est"] for c in rec.topic("/edge/command")]
    assert est and all(abs(h - 0.5) < 0.02 for h in est[len(est) // 2 :])
    switch = [m for m in rec.topic("/edge/mission") if m.get("event") == "switch"]
    assert switch and switch[0]["mission"]["name"] == "bus_circle"
    assert max(resolve(edge_log(rec_path))["max_abs"].values()) <= 1e-6
