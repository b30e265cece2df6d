"""MAVSDK through its gRPC API (`mavsdk-grpc`, which bundles mavsdk_server), written as MAVSDK's
own documented examples are (takeoff_and_land.py, offboard_attitude.py, mission.py,
telemetry.py): wait for the connection and for the health's global position and home, arm,
take off, fly an offboard attitude sequence, read the position on the globe and locally, upload
and download a mission, fly it on board in AUTO.MISSION, land. Nothing changes but the address.

The vehicle is its own process (`edgempc vehicle --connect udpout:...`) with a home away from the
default, so the position MAVSDK reports is checked against the configured one.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pymap3d
import pytest

pytestmark = pytest.mark.realtime

try:
    from mavsdk_grpc import System
    from mavsdk_grpc.mission import MissionItem, MissionPlan
    from mavsdk_grpc.offboard import Attitude
    from mavsdk_grpc.telemetry import FixType, FlightMode
except ImportError as exc:
    pytest.skip(
        f"mavsdk-grpc not installed ({exc}); pip install -e '.[test]'", allow_module_level=True
    )

ROOT = Path(__file__).resolve().parents[1]
HOME = (-33.8688, 151.2093, 20.0)  # not PX4's default: the vehicle's settings must show
# The mission: a 1.5 m square of 4 waypoints (north, east) at 1.5 m above home.
SQUARE = [(1.5, 0.0), (1.5, 1.5), (0.0, 1.5), (0.0, 0.0)]
ALT_M = 1.5


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def square_plan() -> MissionPlan:
    items = []
    for n, e in SQUARE:
        lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *HOME)
        items.append(
            MissionItem(
                lat, lon, ALT_M, float("nan"), False, float("nan"), float("nan"),
                MissionItem.CameraAction.NONE, float("nan"), float("nan"), 0.4, float("nan"),
                float("nan"), MissionItem.VehicleAction.NONE,
            )
        )  # fmt: skip
    return MissionPlan(items)


async def run(udp_port: int, grpc_port: int) -> dict:
    out: dict = {}
    drone = System(port=grpc_port)
    await drone.connect(system_address=f"udpin://127.0.0.1:{udp_port}")

    print("Waiting for drone to connect...")
    async for state in drone.core.connection_state():
        if state.is_connected:
            break
    print("Waiting for drone to have a global position estimate...")
    async for health in drone.telemetry.health():
        if health.is_global_position_ok and health.is_home_position_ok:
            out["health"] = health
            break

    async def position_rate() -> None:
        stamps, positions = [], []
        async for position in drone.telemetry.position():
            stamps.append(time.monotonic())
            positions.append(position)
            if len(positions) >= 6:
                break
        out["position_hz"] = 5 / (stamps[-1] - stamps[0])  # 5 intervals, first to last
        out["position"] = positions[-1]

    async def gps_info() -> None:
        async for gps in drone.telemetry.gps_info():
            out["gps"] = gps
            break

    async def home() -> None:
        async for home in drone.telemetry.home():
            out["home"] = home
            break

    await asyncio.gather(position_rate(), gps_info(), home())

    plan = square_plan()
    await drone.mission.set_return_to_launch_after_mission(False)
    await drone.mission.upload_mission(plan)
    out["downloaded"] = (await drone.mission.download_mission()).mission_items

    print("-- Arming")
    await drone.action.arm()
    await drone.action.set_takeoff_altitude(ALT_M)
    print("-- Taking off")
    await drone.action.takeoff()
    async for mode in drone.telemetry.flight_mode():
        if mode == FlightMode.HOLD:  # PX4 loiters when the take-off is done
            break
    async for pv in drone.telemetry.position_velocity_ned():
        out["takeoff_down_m"] = pv.position.down_m
        break

    print("-- Setting initial setpoint")
    await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
    print("-- Starting offboard")
    await drone.offboard.start()
    print("-- Roll 5 deg at hover thrust")
    await drone.offboard.set_attitude(Attitude(5.0, 0.0, 0.0, 0.5))
    await asyncio.sleep(0.8)
    async for pv in drone.telemetry.position_velocity_ned():
        out["v_east_mps"] = pv.velocity.east_m_s
        break
    await drone.offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
    print("-- Stopping offboard")
    await drone.offboard.stop()

    print("-- Starting mission")
    progress = []
    await drone.mission.start_mission()
    async for p in drone.mission.mission_progress():
        progress.append((p.current, p.total))
        if p.current == p.total:
            break
    out["progress"] = progress
    out["finished"] = await drone.mission.is_mission_finished()
    async for pv in drone.telemetry.position_velocity_ned():
        out["mission_end_ned"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
        break

    print("-- Landing")
    await drone.action.land()
    async for in_air in drone.telemetry.in_air():
        if not in_air:
            break
    async for armed in drone.telemetry.armed():
        if not armed:
            break
    return out


def test_a_program_written_as_mavsdks_examples_flies_the_vehicle(tmp_path):
    cfg = tmp_path / "vehicle.toml"
    cfg.write_text(f"home_lat_deg = {HOME[0]}\nhome_lon_deg = {HOME[1]}\nhome_alt_m = {HOME[2]}\n")
    udp, grpc = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "edgempc.cli", "vehicle", "--connect", f"udpout:127.0.0.1:{udp}",
         "--vehicle-config", str(cfg)],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "vehicle.log").open("w"),
    )  # fmt: skip
    try:
        out = asyncio.run(asyncio.wait_for(run(udp, grpc), 60.0))
    finally:
        vehicle.terminate()
        vehicle.wait(5)
    print({k: v for k, v in out.items() if k not in ("downloaded", "health", "gps", "home")})
    h = out["health"]
    assert h.is_local_position_ok and h.is_armable and h.is_gyrometer_calibration_ok
    assert out["position_hz"] >= 4.0
    pos, home = out["position"], out["home"]
    assert (pos.latitude_deg, pos.longitude_deg) == pytest.approx(HOME[:2], abs=1e-6)
    assert pos.absolute_altitude_m == pytest.approx(HOME[2], abs=0.05)
    assert (home.latitude_deg, home.longitude_deg) == pytest.approx(HOME[:2], abs=1e-6)
    assert out["gps"].fix_type == FixType.FIX_3D and out["gps"].num_satellites >= 8
    got = out["downloaded"]
    assert len(got) == 4
    for item, want in zip(got, square_plan().mission_items, strict=True):
        assert item.latitude_deg == pytest.approx(want.latitude_deg, abs=2e-7)
        assert item.longitude_deg == pytest.approx(want.longitude_deg, abs=2e-7)
        assert item.relative_altitude_m == pytest.approx(ALT_M, abs=1e-3)
    assert out["takeoff_down_m"] == pytest.approx(-ALT_M, abs=0.2)
    assert out["v_east_mps"] > 0.3  # rolled right: it accelerated east
    # Every item reached (MISSION_ITEM_REACHED / MISSION_CURRENT), in order, and it ends at
    # the last waypoint (0.4 m acceptance; MAVSDK reads a finished mission).
    assert out["progress"][-1] == (4, 4) and out["finished"]
    currents = [c for c, _ in out["progress"]]
    assert currents == sorted(currents) and {1, 2, 3, 4} <= set(currents)
    n, e, d = out["mission_end_ned"]
    assert math.dist((n, e, d), (0.0, 0.0, -ALT_M)) < 0.5
