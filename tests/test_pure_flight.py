"""The pure steps alone (tests/pure_flight.py: ControlStep and VehicleCore called directly in
sim time, every message through the codec) fly a whole short mission within the tracking
bound; and the in-process lockstep run (edgempc.inprocess: EdgeNode with its handshake and
LockstepScheduler, LockstepVehicle, the in-memory link) is that same flight, bit for bit: the
wrappers add time and transport, no behaviour. Noise, jitter and loss on, so that the noise
stream, the link model's draws and the lost states are pinned too."""

from __future__ import annotations

import json

import numpy as np
import pytest

from edgempc.inprocess import fly_in_process
from edgempc.run_settings import resolve
from failsafe.monitor import Mode
from mavlink_bridge import frames
from runlog.reader import read_log
from tests.closed_loop_util import write_mission
from tests.pure_flight import fly_pure
from tests.test_inprocess import WALL_FIELDS

LINK = {
    "uplink": {"delay_ms": 20.0, "jitter_ms": 5.0, "loss": 0.1},
    "downlink": {"delay_ms": 30.0, "jitter_ms": None, "loss": None},
}
# A command's MAVLink sequence number counts every frame the edge sent before it, and the
# handshake's clock-sync requests are nothing the pure flight needs to send.
SEQ = {"seq"}


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    return write_mission(
        tmp_path_factory.mktemp("m") / "m.toml", name="pure", kind="circle", duration_s=4.0,
        takeoff_s=2.0, hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


def _settings(mission: str, physics: str):
    return resolve(
        lockstep=True, mission=mission, seed=11, sensor_noise=True, lockstep_physics=physics,
        **LINK,
    )  # fmt: skip


@pytest.fixture(scope="module")
def pure(mission):
    return fly_pure(_settings(mission, "python"))


def _in_process(mission: str, physics: str, out):
    flight = fly_in_process(_settings(mission, physics), out, progress=lambda _: None)
    assert flight.code == 0 and flight.result.completed, flight.result.reason
    return read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")


def _records(records: list[dict], drop: set[str] = frozenset()) -> list[str]:
    skip = WALL_FIELDS | drop
    return [
        json.dumps({k: v for k, v in r.items() if k not in skip}, sort_keys=True) for r in records
    ]


def test_the_pure_steps_fly_a_whole_mission_within_the_tracking_bound(pure):
    assert pure.decision == "landed"
    core = pure.core
    assert not core.armed and core.fs.mode is Mode.DISARMED  # settled, then disarmed
    assert pure.unanswered == 0 and pure.lost_states > 10  # the uplink's 10 % loss happened
    assert pure.control.mpc.failures == 0
    mission = pure.mission
    t_m = np.array([r["t_vehicle_s"] for r in pure.truth]) - pure.t0_vehicle_s
    p = np.array([frames.ned_to_model_vec(r["pos_ned_m"]) for r in pure.truth])
    traj = (t_m >= mission.t_traj_start_s) & (t_m < mission.t_traj_end_s)
    ref, _ = mission.reference(t_m[traj])
    dist = np.linalg.norm(p[traj] - ref, axis=1)
    assert traj.sum() > 300
    assert dist.max() <= 0.25 and np.sqrt(np.mean(dist**2)) <= 0.10, dist.max()


def test_the_in_process_lockstep_run_is_the_pure_flight_bit_for_bit(pure, mission, tmp_path):
    vehicle, edge = _in_process(mission, "python", tmp_path)
    truth = _records(vehicle.topic("/vehicle/truth"))
    assert len(truth) > 500 and truth == _records(pure.truth)
    commands = _records(edge.topic("/edge/command"), SEQ)
    assert len(commands) > 200 and commands == _records(pure.commands, SEQ)
    # Each command applied at the same vehicle time, each plan kept at the same time, and the
    # failsafe's path the same.
    topics = (("/vehicle/command", SEQ), ("/vehicle/plan", set()), ("/vehicle/failsafe", set()))
    for topic, drop in topics:
        ours = pure.vehicle_records[topic]
        assert len(ours) > 0 and _records(vehicle.topic(topic), drop) == _records(ours, drop)


def test_the_default_compiled_physics_flies_the_pure_flight_to_rounding(pure, mission, tmp_path):
    """The compiled period agrees with `dynamics.step` to rounding, not bit for bit (CasADi
    orders the arithmetic differently, vehicle_sim/period.py): the same bound as between the
    two physics in lockstep (tests/test_lockstep.py), 1e-9, on the truth and the commands."""
    vehicle, edge = _in_process(mission, "compiled", tmp_path)
    truth, ours = vehicle.topic("/vehicle/truth"), pure.truth
    assert [(r["t_vehicle_s"], r["mode"], r["landed"]) for r in truth] == [
        (r["t_vehicle_s"], r["mode"], r["landed"]) for r in ours
    ]
    pos = np.array([r["pos_ned_m"] for r in truth]) - [r["pos_ned_m"] for r in ours]
    assert np.abs(pos).max() <= 1e-9
    commands, ours = edge.topic("/edge/command"), pure.commands
    assert [c["time_boot_ms"] for c in commands] == [c["time_boot_ms"] for c in ours]
    u = np.array([c["u"] for c in commands]) - [c["u"] for c in ours]
    assert np.abs(u).max() <= 1e-9
    counters = vehicle.topic("/vehicle/counters")[-1]
    assert counters["compiled_steps"] >= 0.8 * counters["steps"]  # the compiled path flew it
