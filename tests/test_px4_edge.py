"""The edge speaks PX4's offboard protocol: it asks for OFFBOARD before flying, and stops
cleanly when the vehicle leaves OFFBOARD (here: a ground station switches it to LOITER)."""

import json
import re
import subprocess
import sys

import pytest

from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import MAV_CMD_DO_SET_MODE, CommandLong
from runlog.reader import read_log
from tests.closed_loop_util import wait_for_line, write_mission

pytestmark = pytest.mark.realtime


def test_ground_station_takes_over_and_the_edge_stops_cleanly(tmp_path):
    mission = write_mission(tmp_path / "m.toml", name="long", kind="circle", duration_s=30.0)
    ctrl = tmp_path / "c.toml"
    ctrl.write_text("offboard_wait_s = 1.0\n")
    out = tmp_path / "run"
    log = tmp_path / "fly.log"
    with log.open("w") as stderr:
        fly = subprocess.Popen(
            [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), "--mission", mission,
             "--controller-config", str(ctrl)],
            stdout=subprocess.DEVNULL, stderr=stderr, text=True,
        )  # fmt: skip
        wait_for_line(log, r"edge: t=.* trajectory")  # airborne, on the trajectory
        port = int(re.search(r"local UDP port (\d+)", (out / "vehicle.log").read_text()).group(1))
        # QGroundControl's ids, which the vehicle takes commands from (configs/vehicle.toml).
        gcs = MavEndpoint.connect(f"udpout:127.0.0.1:{port}", 255, 190)
        loiter = (1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0)  # custom mode AUTO.LOITER
        gcs.send(CommandLong(MAV_CMD_DO_SET_MODE, loiter))
        fly.wait(timeout=60)
        gcs.close()
    err = log.read_text()
    assert fly.returncode == 3, err[-2000:]
    assert "edge: vehicle in OFFBOARD" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["reason"] == "the vehicle left OFFBOARD for 1.0 s" and not s["completed"]
    truth = read_log(out / "vehicle.mcap").topic("/vehicle/truth")
    assert min(-m["pos_ned_m"][2] for m in truth[-50:]) > 0.5  # still loitering, in the air
