"""A fleet's physics tick without sockets or a clock (vehicle_sim/fleet_tick.py): a vehicle's
own step runs only on the ticks something is due for it, and what every vehicle sends, logs and
flies is what stepping every vehicle on every tick gives, bit for bit."""

from __future__ import annotations

import functools

import numpy as np

from edgempc.vehicle_cmd import stagger_streams
from failsafe.monitor import FailsafeConfig, Mode
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import CommandLong, Inbound, SetAttitudeTarget
from vehicle_sim.core import StepOutput, VehicleCore
from vehicle_sim.disturbances import SensorNoiseConfig, WindConfig
from vehicle_sim.fleet_tick import FleetTick
from vehicle_sim.settings import VehicleConfig

EDGE = (255, 191)
LEVEL = (1.0, 0.0, 0.0, 0.0)
ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))
GPS_20HZ = CommandLong(
    mm.MAV_CMD_SET_MESSAGE_INTERVAL, (float(mm.MSG_ID_GLOBAL_POSITION_INT), 50_000.0, 0, 0, 0, 0, 0)
)


def _plain(v):
    """A log payload as exact plain values (arrays as tuples of floats)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, np.ndarray | list | tuple):
        return tuple(_plain(x) for x in v)
    if isinstance(v, np.floating | np.integer | np.bool_):
        return v.item()
    return v


class Log:
    def __init__(self) -> None:
        self.records: list = []

    def log(self, topic, payload, publish_time_ns, schema=None) -> None:
        self.records.append((topic, publish_time_ns, _plain(payload)))


class Member:
    """What a vehicle server is to the tick: its core and where its output goes."""

    def __init__(self, core: VehicleCore) -> None:
        self.core = core
        self.sent: list = []

    def _send_state(self, msgs) -> None:
        if msgs:
            self.sent.append(("state", self.core.step_index, list(msgs)))

    def _after_tick(self, out: StepOutput) -> None:
        if out.messages:
            self.sent.append(("tick", self.core.step_index, list(out.messages)))
        if out.counters_due:
            self.core.log_counters({})


def _fleet(k: int, faults: bool = True) -> list[Member]:
    members = []
    for i in range(k):
        noise = SensorNoiseConfig(0.05, 0.02, 0.005) if i % 2 else SensorNoiseConfig()
        wind = WindConfig(sigma_mps=(0.5, 0.5, 0.2)) if i == 2 else WindConfig()
        cfg = VehicleConfig(seed=i + 1, noise=noise, wind=wind)
        # Vehicle 0 climbs through its ceiling; the last one's edge falls silent: HOLD, LAND.
        fs = FailsafeConfig(geofence_max_alt_m=1.0) if i == 0 and faults else FailsafeConfig()
        if i == k - 1 and faults:
            fs = FailsafeConfig(hold_timeout_s=0.5)
        members.append(Member(VehicleCore(cfg, fs, log_sink=Log())))
    stagger_streams([m.core for m in members])
    return members


def _handle(fleet: FleetTick, i: int, msg) -> None:
    core = fleet.sync(i)
    core.handle(core.t_sim_s + 1e-4, Inbound(msg, *EDGE, t_rx_ns=0))
    fleet.handled(i)


def _fly(lazy: bool, k: int = 5, ticks: int = 4800) -> tuple[list[Member], list[list[int]]]:
    """Arm, climb and fly on the edge's 50 Hz commands; vehicle 1 asks for a faster stream,
    vehicle 3 rests on the ground until it is armed at 1 s and commanded at 2 s, the last
    vehicle's edge goes quiet at 1.5 s. Returns the members and, per tick, the vehicles whose
    own steps ran."""
    members = _fleet(k)
    fleet = FleetTick(members, lazy)
    looked = []
    for t in range(ticks):
        for i, m in enumerate(members):
            if t == (1200 if i == 3 else 0):
                _handle(fleet, i, ARM)
            if i == 1 and t == 900:
                _handle(fleet, i, GPS_20HZ)
            quiet = (i == k - 1 and t > 1800) or (i == 3 and t < 2400)
            if t % 24 == (6 * i) % 24 and not quiet:
                hover = m.core.p.hover_thrust
                thrust = hover + 0.08 if t % 2400 < 700 else hover
                stamp = int(round(fleet.sync(i).t_sim_s * 1000))
                _handle(fleet, i, SetAttitudeTarget(stamp, LEVEL, thrust))
        fleet.tick()
        looked.append(list(fleet.looked_at))
    fleet.sync_all()
    return members, looked


def test_stepping_only_what_is_due_sends_logs_and_flies_what_stepping_all_does():
    lazy, looked = _fly(True)
    eager, every = _fly(False)
    assert all(len(v) == 5 for v in every)
    for a, b in zip(lazy, eager, strict=True):
        assert a.sent == b.sent
        assert a.core.log.records == b.core.log.records
        np.testing.assert_array_equal(a.core.state, b.core.state)
        assert a.core.counters == b.core.counters and a.core.hover == b.core.hover
        assert a.core.step_index == b.core.step_index == 4800
    # What the flight went through: the ceiling's HOLD and hand-back, the quiet edge's LAND.
    taken = [
        [
            (p["to"], p["cause"].split(" (")[0])
            for t, _, p in m.core.log.records
            if t == "/vehicle/failsafe"
        ]
        for m in lazy
    ]
    assert ("HOLD", "left the geofence") in taken[0] and taken[0][-1][0] == "EDGE", taken[0]
    assert taken[1] == [("IDLE", "armed"), ("EDGE", "edge commands arriving")], taken[1]
    assert [to for to, _ in taken[-1]][-2:] == ["HOLD", "LAND"], taken[-1]
    assert taken[3][:2] == [("IDLE", "armed"), ("EDGE", "edge commands arriving")], taken[3]
    assert not lazy[3].core.landed
    # Resting on the ground, and in steady flight, most vehicle-ticks are skipped.
    resting = np.mean([3 in v for v in looked[100:1200]])
    assert resting < 0.1, resting
    assert np.mean([len(v) for v in looked[3500:]]) < 1.5


def _last(m: Member, n: int) -> list[tuple[str, int]]:
    return [entry[:2] for entry in m.sent[-n:]]


def _counted(begin_step, stepped: list[int], i: int, *args):
    stepped.append(i)
    return begin_step(*args)


def test_a_state_due_for_one_vehicle_steps_that_vehicle_alone():
    members = _fleet(5, faults=False)
    fleet = FleetTick(members, lazy=True)
    for i in range(5):
        _handle(fleet, i, ARM)
    for t in range(1200):
        for i, m in enumerate(members):
            if t % 24 == 0 and t < 960:
                stamp = int(round(fleet.sync(i).t_sim_s * 1000))
                _handle(fleet, i, SetAttitudeTarget(stamp, LEVEL, m.core.p.hover_thrust + 0.05))
        fleet.tick()
    # No command for 0.2 s (under the link timeout): only streams fall due now.
    assert all(m.core.fs.mode is Mode.EDGE and not m.core.landed for m in members)
    stepped: list[int] = []
    for i, m in enumerate(members):  # whose own step runs
        m.core.begin_step = functools.partial(_counted, m.core.begin_step, stepped, i)
    alone, idle = set(), 0
    for _ in range(48):
        stepped.clear()
        fleet.tick()
        states = [i for i, m in enumerate(members) if ("state", fleet.k) in _last(m, 2)]
        assert set(states) <= set(stepped)  # a vehicle that sends its state was stepped
        if len(states) == 1 and stepped == states:
            alone.add(states[0])
        idle += not stepped
    # Each vehicle's state ticks spread over the period: on some, it alone was stepped.
    assert len(alone) >= 3, alone
    assert idle >= 24, idle  # and on most ticks, no vehicle's own step ran at all
