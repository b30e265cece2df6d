"""A fleet flown by two processes: one edge process serving K vehicles, one vehicle process
simulating them. The vehicle side's batched physics against the one-vehicle step, the streams
spread over the ticks, and a fleet of 5 in real time with its per-vehicle reports."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from edgempc.fleet import fly_fleet
from edgempc.run_settings import resolve
from edgempc.vehicle_cmd import stagger_streams
from failsafe.monitor import FailsafeConfig
from mavlink_bridge.messages import MSG_ID_LOCAL_POSITION_NED
from runlog.reader import read_log
from tests.closed_loop_util import write_mission
from vehicle_sim import dynamics, telemetry
from vehicle_sim.batch_step import BatchStep
from vehicle_sim.core import VehicleCore
from vehicle_sim.params import VehicleParams
from vehicle_sim.settings import VehicleConfig


def _airborne(rng: np.random.Generator) -> np.ndarray:
    s = dynamics.make_state()
    s[dynamics.POS] = rng.uniform(-2, 2, 3) - np.array([0, 0, 3.0])
    s[dynamics.VEL] = rng.uniform(-1, 1, 3)
    q = np.array([1.0, *rng.uniform(-0.1, 0.1, 3)])
    s[dynamics.QUAT] = q / np.linalg.norm(q)
    return s


def test_the_batched_step_is_the_vehicles_own_step_to_rounding():
    rng = np.random.default_rng(4)
    params = [VehicleParams(), dataclasses.replace(VehicleParams(), hover_thrust=0.56)]
    params *= 3
    batch = BatchStep(params)
    expected = []
    for i, p in enumerate(params):
        s = _airborne(rng)
        q = np.array([1.0, *rng.uniform(-0.2, 0.2, 3)])
        cmd = dynamics.AttitudeCmd(tuple(q / np.linalg.norm(q)), float(rng.uniform(0.2, 0.9)))
        wind = rng.uniform(-2, 2, 3)
        qc, thrust = dynamics.unpack_cmd(cmd)
        batch.x[i], batch.cmds[i, :4], batch.cmds[i, 4], batch.winds[i] = s, qc, thrust, wind
        expected.append(dynamics.step(s, cmd, p, p.dt_s, wind)[0])
    np.testing.assert_allclose(batch.run(), np.array(expected), rtol=0, atol=1e-12)


def test_a_core_takes_a_batched_step_only_in_the_air():
    """In the air the batched state stands; on the ground the contact rules step it."""
    core = VehicleCore(VehicleConfig(), FailsafeConfig())
    applied, wind = core.begin_step()
    ground = core.state.copy()
    nonsense = np.full_like(ground, 7.0)  # a batched row the ground step must not take
    core.finish_step(applied, wind, nonsense)
    assert core.state[dynamics.PZ] == 0.0 and core.landed  # resting: contact rules
    core.state = _airborne(np.random.default_rng(1))
    applied, wind = core.begin_step()
    flown = core.state.copy()
    flown[dynamics.PZ] -= 0.001
    core.finish_step(applied, wind, flown)
    np.testing.assert_array_equal(core.state, flown)
    assert not core.landed


def test_streams_of_a_fleet_are_spread_over_the_ticks():
    cores = [VehicleCore(VehicleConfig(), FailsafeConfig()) for _ in range(25)]
    stagger_streams(cores)
    p = cores[0].p
    ticks = round(p.physics_rate_hz / cores[0].stream_rate_hz(MSG_ID_LOCAL_POSITION_NED))
    per_tick = np.zeros(ticks, dtype=int)
    for c in cores:
        for k in range(1, ticks + 1):
            rate = c.stream_rate_hz(MSG_ID_LOCAL_POSITION_NED)
            per_tick[k - 1] += telemetry.rate_due(k + c.stream_phase, rate, p.physics_rate_hz)
    assert per_tick.sum() == 25  # each vehicle once per stream period
    assert per_tick.max() <= -(-25 // ticks)  # as even as the ticks allow


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    return write_mission(
        tmp_path_factory.mktemp("m") / "m.toml", name="fleet", kind="circle", duration_s=4.0,
        takeoff_s=2.0, hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


def _step_ms(run) -> np.ndarray:
    commands = read_log(run / "edge.mcap").topic("/edge/command")
    return np.array([(c["t_send_ns"] - c["t_state_rx_ns"]) / 1e6 for c in commands])


@pytest.mark.realtime
@pytest.mark.timing  # seven processes' worth of work on two cores: alone, not beside another
def test_a_fleet_of_five_flies_from_one_edge_and_one_vehicle_process(tmp_path, short):
    out = tmp_path / "fleet"
    settings = resolve(mission=short, horizon=20, rate_hz=50.0)
    summaries = fly_fleet(5, out, settings, timeout_s=120, quiet=True)
    fleet = json.loads((out / "fleet.json").read_text())
    assert fleet["processes"] == "shared" and fleet["all_completed"] is True
    # Two processes, so one log each beside the K run folders.
    assert (out / "edge.log").exists() and (out / "vehicle.log").exists()
    assert "--vehicles 5" in " ".join(read_log(out / "vehicle_1" / "edge.mcap").metadata["run"]
                                      ["argv"].split())  # fmt: skip
    for s in summaries:
        run = out / f"vehicle_{s['vehicle']}"
        assert s["completed"] is True, s.get("reason", s.get("error"))
        assert s["tracking"]["max_m"] <= 0.25 and s["tracking"]["rms_m"] <= 0.10, s["tracking"]
        assert (run / "report.md").exists() and (run / "summary.json").exists()
        vehicle = read_log(run / "vehicle.mcap")
        sysid = json.loads(vehicle.metadata["vehicle_config"]["json"])["system_id"]
        assert sysid == s["vehicle"]
        assert len(vehicle.topic("/vehicle/command")) > 100
    # The shared loop sleeps while no vehicle is due: five vehicles are far from its capacity
    # (a loop that polled without waiting would be busy all the time).
    busy = read_log(out / "vehicle_1" / "edge.mcap").topic("/edge/result")[-1]["loop_busy"]
    assert 0.0 < busy < 0.9, busy
