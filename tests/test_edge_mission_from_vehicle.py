"""A mission of 4 waypoints uploaded with MAVSDK's mission API (gRPC) is downloaded by the edge
(`edgempc edge --mission from-vehicle`) and flown by the MPC: every waypoint passed within the
0.4 m acceptance, measured on the vehicle's true position; the edge's folder, with no vehicle log
in it, gets its own summary.json.

The vehicle is one process (udpout to one port); MAVSDK listens there first, uploads and is
stopped, then the edge listens on the same port and flies.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pymap3d
import pytest

from edgempc.report import tracking
from runlog.reader import read_log
from tests.closed_loop_util import write_mission

pytestmark = pytest.mark.realtime

try:
    from mavsdk_grpc import System
    from mavsdk_grpc.mission import MissionItem, MissionPlan
except ImportError as exc:
    pytest.skip(f"mavsdk-grpc not installed ({exc})", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
PX4_HOME = (47.397742, 8.545594, 488.0)  # the vehicle's default home
# (north, east, height above home): a 1 m square, the points the edge must pass.
POINTS = [(1.0, 0.0, 1.0), (1.0, 1.0, 1.2), (0.0, 1.0, 1.2), (0.0, 0.0, 1.0)]


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def upload(udp_port: int, grpc_port: int) -> int:
    drone = System(port=grpc_port)
    await drone.connect(system_address=f"udpin://127.0.0.1:{udp_port}")
    async for state in drone.core.connection_state():
        if state.is_connected:
            break
    items = []
    for n, e, h in POINTS:
        lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *PX4_HOME)
        items.append(
            MissionItem(
                lat, lon, h, float("nan"), True, float("nan"), float("nan"),
                MissionItem.CameraAction.NONE, float("nan"), float("nan"), 0.4, float("nan"),
                float("nan"), MissionItem.VehicleAction.NONE,
            )
        )  # fmt: skip
    await drone.mission.set_return_to_launch_after_mission(False)
    await drone.mission.upload_mission(MissionPlan(items))
    n = len((await drone.mission.download_mission()).mission_items)
    drone._stop_mavsdk_server()  # frees the UDP port for the edge
    return n


def test_the_edge_flies_a_mission_uploaded_with_mavsdk_within_the_acceptance(tmp_path):
    udp, grpc = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    vdir, edir = tmp_path / "vehicle", tmp_path / "edge"
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "edgempc.cli", "vehicle", "--connect", f"udpout:127.0.0.1:{udp}",
         "--out", str(vdir)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=(tmp_path / "vehicle.log").open("w"),
    )  # fmt: skip
    # The waypoints mission's speed and acceptance, with short phases around it.
    template = write_mission(
        tmp_path / "quick.toml", name="quick", kind="waypoints", waypoints_m=[[0.0, 0.0, 1.0]],
        speed_mps=0.8, acceptance_m=0.4, takeoff_s=2.0, hover_s=0.5, brake_s=0.5,
        land_speed_mps=0.8,
    )  # fmt: skip
    try:
        assert asyncio.run(asyncio.wait_for(upload(udp, grpc), 30.0)) == 4
        edge = subprocess.run(
            [sys.executable, "-m", "edgempc.cli", "edge", "--connect", f"udpin:127.0.0.1:{udp}",
             "--mission", f"from-vehicle:{template}", "--out", str(edir)],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=90,
        )  # fmt: skip
    finally:
        vehicle.terminate()
        vehicle.wait(10)
    assert edge.returncode == 0, edge.stderr[-3000:]
    assert "mission from the vehicle: 4 waypoints" in edge.stderr
    track, _ = tracking(read_log(vdir / "vehicle.mcap"), read_log(edir / "edge.mcap"))
    assert track["waypoints_total"] == 4 and track["waypoints_reached"] == 4, track
    summary = json.loads((edir / "summary.json").read_text())
    assert summary["vehicle_log"] is False and summary["completed"] is True
    assert summary["mission"] == "from-vehicle"
    assert summary["tracking_estimated"]["waypoints_reached"] == 4
