"""A real MAVLink tool against the vehicle: MAVSDK (in-process native library, `pip install
mavsdk`) as a ground station flies the vehicle process the way it would fly a PX4.

The vehicle runs as its own process (`edgempc vehicle --connect udpout:...`) and talks to MAVSDK
through a small UDP relay in this test, which can drop MAVSDK's SET_ATTITUDE_TARGET frames: that
is how "the ground station's setpoints stop" is made to happen while MAVSDK keeps watching.
"""

import asyncio
import os
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime

try:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
except ImportError as exc:  # only a missing package skips; a broken native library fails
    pytest.skip(f"mavsdk not installed ({exc}); pip install -e '.[test]'", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
SET_ATTITUDE_TARGET_ID = 82


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Relay:
    """vehicle <-> MAVSDK datagram relay that can drop MAVSDK's attitude setpoints."""

    def __init__(self, mavsdk_port: int) -> None:
        self.to_vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_vehicle.bind(("127.0.0.1", 0))
        self.port = self.to_vehicle.getsockname()[1]  # the vehicle's udpout target
        self.to_mavsdk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.to_mavsdk.bind(("127.0.0.1", 0))
        self.mavsdk = ("127.0.0.1", mavsdk_port)
        self.vehicle: tuple[str, int] | None = None
        self.drop_setpoints = False
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = [self.to_vehicle, self.to_mavsdk]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if s is self.to_vehicle:
                    self.vehicle = addr
                    self.to_mavsdk.sendto(data, self.mavsdk)
                elif self.vehicle is not None:
                    # MAVLink 2 frame: 0xFD, len, incompat, compat, seq, sysid, compid, msgid[3]
                    msgid = int.from_bytes(data[7:10], "little") if data[:1] == b"\xfd" else -1
                    if self.drop_setpoints and msgid == SET_ATTITUDE_TARGET_ID:
                        self.dropped += 1
                        continue
                    self.to_vehicle.sendto(data, self.vehicle)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.to_vehicle.close()
        self.to_mavsdk.close()


async def wait_for(get, predicate, timeout_s: float, what: str):
    """Poll an awaitable getter until predicate(value) holds."""
    end = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < end:
        value = await get()
        if predicate(value):
            return value
        await asyncio.sleep(0.05)
    raise AssertionError(f"{what}: still {value!r} after {timeout_s} s")


async def measure_rate_hz(tel: TelemetryAsync, seconds: float) -> float:
    stamps = []
    gen = tel.subscribe_position_velocity_ned()
    end = time.monotonic() + seconds
    async for _ in gen:
        stamps.append(time.monotonic())
        if stamps[-1] >= end:
            break
    await gen.aclose()
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


async def fly(mavsdk_port: int, relay: Relay) -> dict:
    out: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{mavsdk_port}")
        drone = await mavsdk.first_autopilot(timeout_s=15.0)
        assert drone is not None, "MAVSDK found no autopilot"
        out["autopilot"] = await drone.autopilot_type()
        tel, action = TelemetryAsync(drone), ActionAsync(drone)
        offboard, param = OffboardAsync(drone), ParamAsync(drone)

        # Telemetry at the configured rate (50 Hz), then at the rate MAVSDK asks for.
        out["rate_default_hz"] = await measure_rate_hz(tel, 1.0)
        await tel.set_rate_position_velocity_ned(20.0)  # SET_MESSAGE_INTERVAL
        await asyncio.sleep(0.1)
        out["rate_set_hz"] = await measure_rate_hz(tel, 1.0)
        await tel.set_rate_position_velocity_ned(50.0)
        await wait_for(tel.flight_mode, lambda m: m == FlightMode.POSCTL, 3, "idle mode")
        await wait_for(tel.landed_state, lambda s: s == LandedState.ON_GROUND, 3, "on ground")

        # Parameters: read, set, and an out-of-range set that the vehicle refuses.
        out["link_timeout"] = await param.get_param_float("FS_LINK_TO_S")
        await param.set_param_float("FS_HOLD_TO_S", 20.0)
        out["hold_timeout"] = await param.get_param_float("FS_HOLD_TO_S")
        try:
            await param.set_param_float("FS_HOLD_TO_S", 5000.0)
            out["refused"] = False
        except ParamError:
            out["refused"] = True
        out["hold_timeout_after_refusal"] = await param.get_param_float("FS_HOLD_TO_S")

        # Arm and take off on board (NAV_TAKEOFF to MIS_TAKEOFF_ALT, set through MAVSDK).
        await action.set_takeoff_altitude(1.5)
        await action.arm()
        await wait_for(tel.armed, bool, 3, "armed")
        await action.takeoff()
        await wait_for(tel.flight_mode, lambda m: m == FlightMode.TAKEOFF, 2, "take-off mode")
        await wait_for(tel.landed_state, lambda s: s == LandedState.TAKING_OFF, 2, "taking off")
        await wait_for(tel.flight_mode, lambda m: m == FlightMode.HOLD, 8, "loiter after take-off")
        out["takeoff_height_m"] = -(await tel.position_velocity_ned()).position.down_m
        await wait_for(tel.landed_state, lambda s: s == LandedState.IN_AIR, 2, "in air")

        # Offboard attitude: 5 deg nose down at hover thrust -> it accelerates north.
        await offboard.set_attitude(Attitude(0.0, -5.0, 0.0, 0.5))
        await asyncio.sleep(0.2)
        await offboard.start()  # DO_SET_MODE OFFBOARD, needs the ACK
        await wait_for(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, 1, "offboard")
        await asyncio.sleep(1.0)
        out["v_north_mps"] = (await tel.position_velocity_ned()).velocity.north_m_s

        # Its setpoints stop reaching the vehicle: the failsafe holds (AUTO.LOITER = HOLD).
        relay.drop_setpoints = True
        t0 = time.monotonic()
        await wait_for(tel.flight_mode, lambda m: m == FlightMode.HOLD, 2, "failsafe hold")
        out["failsafe_after_s"] = time.monotonic() - t0
        out["dropped"] = relay.dropped
        await offboard.stop()
    return out


def test_mavsdk_flies_the_vehicle_like_a_px4(tmp_path):
    mavsdk_port = free_udp_port()
    relay = Relay(mavsdk_port)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    vehicle = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "edgempc.cli",
            "vehicle",
            "--connect",
            f"udpout:127.0.0.1:{relay.port}",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "vehicle.log").open("w"),  # a file: a full pipe would stall it
    )
    try:
        out = asyncio.run(asyncio.wait_for(fly(mavsdk_port, relay), 50.0))
    finally:
        vehicle.terminate()
        try:
            vehicle.wait(5)
        except subprocess.TimeoutExpired:
            vehicle.kill()
        relay.close()
    print(out)
    print((tmp_path / "vehicle.log").read_text()[-2000:])
    assert out["autopilot"] == Autopilot.PX4
    assert out["rate_default_hz"] == pytest.approx(50.0, rel=0.15)
    assert out["rate_set_hz"] == pytest.approx(20.0, rel=0.15)
    assert out["link_timeout"] == pytest.approx(0.25)
    assert out["hold_timeout"] == pytest.approx(20.0)
    assert out["refused"] and out["hold_timeout_after_refusal"] == pytest.approx(20.0)
    assert out["takeoff_height_m"] == pytest.approx(1.5, abs=0.2)
    assert out["v_north_mps"] > 0.3
    assert out["dropped"] > 0 and out["failsafe_after_s"] < 1.5
