"""Ride-through in real time over real UDP: `edgempc fly` with a blackout mid-circle. The edge's
plans cross the real link, are judged on the vehicle's clock, and carry the vehicle through."""

import json
import subprocess
import sys

import pytest

from runlog.reader import read_log
from tests.closed_loop_util import write_mission

pytestmark = pytest.mark.realtime


def test_a_blackout_mid_circle_is_ridden_through_in_real_time(tmp_path):
    mission = write_mission(
        tmp_path / "m.toml", name="rt", kind="circle", takeoff_s=2.0, hover_s=1.0,
        duration_s=6.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), "--mission", mission]
    cmd += ["--blackout", "6:1.5"]  # mission time: 3 s into the circle
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"], s["reason"]
    chain = [(t["from"], t["to"]) for t in s["failsafe"]["transitions"]]
    assert ("EDGE", "RIDE_THROUGH") in chain and ("RIDE_THROUGH", "EDGE") in chain, chain
    assert ("EDGE", "HOLD") not in chain and s["failsafe"]["hold_s"] == 0.0
    assert s["failsafe"]["ride_through_s"] >= 1.0
    # Held where the link died, the vehicle would trail the circle (0.47 m/s) by ~0.7 m.
    assert s["tracking"]["max_m"] <= 0.15, s["tracking"]
    vehicle = read_log(out / "vehicle.mcap")
    assert len(vehicle.topic("/vehicle/plan")) >= 40  # 10 Hz, kept on the vehicle's clock
