"""The vehicle against strangers and a misbehaving edge, stepped in sim time with no socket or
clock: every message still goes through the real MAVLink codec, the core's handlers and its
physics, and the "edge" is a position controller flying toward a target (failsafe's own hold
law, a stand-in for the MPC that behaves like one near a target it cannot reach)."""

from __future__ import annotations

import numpy as np
import pytest

from failsafe.hold_controller import hold_command
from failsafe.monitor import FailsafeConfig, Mode
from mavlink_bridge import messages as mm
from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import (
    ARM_DISARM_FORCE_MAGIC,
    CommandAck,
    CommandLong,
    MavResult,
    ParamSet,
    ParamValue,
    SetAttitudeTarget,
)
from vehicle_sim import dynamics, px4
from vehicle_sim.core import StepOutput, VehicleCore
from vehicle_sim.settings import VehicleConfig

EDGE, GCS, STRANGER = (255, 191), (245, 190), (42, 1)


class RecordingLog:
    """What the vehicle logs, by topic (stands in for the runner's MCAP writer)."""

    def __init__(self) -> None:
        self.topics: dict[str, list[dict]] = {}

    def log(self, topic, payload, publish_time_ns, schema=None) -> None:
        self.topics.setdefault(topic, []).append(dict(payload))


class Core:
    """The vehicle core stepped by hand, as a runner steps it: `send` delivers a message from
    a sender through the codec at the current sim time, `step` runs physics steps, and what the
    vehicle sends goes back through the codec to `replies`."""

    def __init__(self, fs_cfg: FailsafeConfig | None = None) -> None:
        self.log = RecordingLog()
        self.v = VehicleCore(VehicleConfig(), fs_cfg or FailsafeConfig(), log_sink=self.log)
        self.vehicle_codec = MavCodec(1, 1)
        self.edge_codec = MavCodec(*EDGE)  # what the vehicle sends, as the edge hears it
        self.codecs = {s: MavCodec(*s) for s in (EDGE, GCS, STRANGER)}
        self.sent: list = []

    def _out(self, out: StepOutput) -> None:
        for msg in out.messages:
            wire = self.vehicle_codec.encode(msg)
            self.sent.extend(m.msg for m in self.edge_codec.decode_datagram(wire, 0))

    def send(self, sender, msg) -> None:
        v = self.v
        for inbound in self.vehicle_codec.decode_datagram(self.codecs[sender].encode(msg), 0):
            self._out(v.handle(v.t_sim_s, inbound))

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._out(self.v.step())

    def replies(self, cls):
        got, self.sent = self.sent, []
        return [m for m in got if isinstance(m, cls)]

    def edge_command(self, target_ned) -> SetAttitudeTarget:
        """The edge's command toward target_ned, stamped with the state it was computed from."""
        s = self.v.state
        q, thrust = hold_command(s[dynamics.POS], s[dynamics.VEL], 0.0, target_ned,
                                 self.v.cfg.hold)  # fmt: skip
        stamp_ms = int(round(self.v.t_sim_s * 1000))
        return SetAttitudeTarget(stamp_ms, tuple(float(c) for c in q), float(thrust))

    def fly_edge(self, target_ned, seconds: float, rate_hz: float = 50.0) -> None:
        per = round(self.v.p.physics_rate_hz / rate_hz)
        for _ in range(round(seconds * rate_hz)):
            self.send(EDGE, self.edge_command(target_ned))
            self.step(per)

    def airborne_in_edge(self, alt_m: float = 1.0) -> None:
        self.send(EDGE, CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0)))
        self.fly_edge((0.0, 0.0, -alt_m), 4.0)
        assert self.v.fs.mode is Mode.EDGE and not self.v.landed
        assert -self.v.state[dynamics.POS][2] == pytest.approx(alt_m, abs=0.1)

    def transitions(self):
        return [
            (m["from"], m["to"], m["cause"]) for m in self.log.topics.get("/vehicle/failsafe", [])
        ]


FORCE_DISARM = CommandLong(
    mm.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, ARM_DISARM_FORCE_MAGIC, 0, 0, 0, 0, 0)
)


def test_a_strangers_force_disarm_in_flight_is_refused_logged_and_changes_nothing():
    core = Core()
    core.airborne_in_edge()
    core.replies(CommandAck)
    core.send(STRANGER, FORCE_DISARM)
    acks = core.replies(CommandAck)
    assert [(a.command, a.result, a.target_system) for a in acks] == [
        (mm.MAV_CMD_COMPONENT_ARM_DISARM, MavResult.DENIED, STRANGER[0])
    ]
    refused = core.log.topics["/vehicle/refused"]
    assert refused[-1] | {"t_vehicle_s": 0} == {
        "t_vehicle_s": 0, "reason": "unknown_sender", "what": "ARM_DISARM",
        "sysid": 42, "compid": 1, "signed": False,
    }  # fmt: skip
    core.fly_edge((0.0, 0.0, -1.0), 1.0)
    assert core.v.armed and core.v.fs.mode is Mode.EDGE
    assert core.v.counters.refused["unknown_sender"] == 1


def test_a_strangers_mode_change_take_off_land_stream_rate_and_param_write_are_refused():
    core = Core()
    core.airborne_in_edge()
    loiter = (1.0, px4.MAIN_AUTO, px4.SUB_AUTO_LOITER, 0, 0, 0, 0)  # base: custom mode enabled
    before_fence = core.v.fs_cfg.geofence_max_alt_m
    for msg in (
        CommandLong(mm.MAV_CMD_DO_SET_MODE, loiter),
        CommandLong(mm.MAV_CMD_NAV_LAND, (0.0,) * 7),
        # Switching the state stream off would starve the edge into a HOLD.
        CommandLong(
            mm.MAV_CMD_SET_MESSAGE_INTERVAL, (mm.MSG_ID_LOCAL_POSITION_NED, -1, 0, 0, 0, 0, 0)
        ),
        ParamSet("GF_MAX_VER_DIST", 0.6, mm.MAV_PARAM_TYPE_REAL32),
    ):
        core.send(STRANGER, msg)
    core.fly_edge((0.0, 0.0, -1.0), 0.5)
    assert core.v.fs.mode is Mode.EDGE and core.v.requested is px4.Requested.NONE
    assert core.v.fs_cfg.geofence_max_alt_m == before_fence
    assert core.v.stream_rate_hz(mm.MSG_ID_LOCAL_POSITION_NED) == core.v.cfg.telemetry_rate_hz
    whats = [r["what"] for r in core.log.topics["/vehicle/refused"] if r["sysid"] == 42]
    assert whats == ["DO_SET_MODE", "NAV_LAND", "SET_MESSAGE_INTERVAL", "PARAM_SET GF_MAX_VER_DIST"]
    # The refused parameter write is answered with the value that stands.
    values = [p for p in core.replies(ParamValue) if p.param_id == "GF_MAX_VER_DIST"]
    assert values and values[-1].value == pytest.approx(before_fence)


def test_reads_stay_open_to_anyone():
    core = Core()
    core.replies(CommandAck)
    core.send(
        STRANGER, CommandLong(mm.MAV_CMD_REQUEST_MESSAGE, (mm.MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
    )
    assert [a.result for a in core.replies(CommandAck)] == [MavResult.ACCEPTED]


def test_an_allowed_ground_stations_force_disarm_works_and_names_it():
    core = Core()
    core.airborne_in_edge()
    core.send(GCS, FORCE_DISARM)
    assert not core.v.armed
    assert core.transitions()[-1] == ("EDGE", "DISARMED", "disarmed by 245/190 (forced, in flight)")
    assert core.log.topics["/vehicle/arming"][-1]["event"] == "disarmed in flight"


def test_a_stranger_spoofing_nothing_cannot_fly_or_trip_the_hold():
    """Setpoints from a stranger: refused, and not counted toward the edge's invalid streak."""
    core = Core(FailsafeConfig(max_invalid_streak=3))
    core.airborne_in_edge()
    for _ in range(20):
        core.send(STRANGER, SetAttitudeTarget(0, (1.0, 0.0, 0.0, 0.0), 0.0))
        core.send(EDGE, core.edge_command((0.0, 0.0, -1.0)))
        core.step(8)
    assert core.v.fs.mode is Mode.EDGE and core.v.invalid_streak == 0
    assert core.v.counters.refused["unknown_sender"] == 20


def test_a_waypoint_above_the_fence_ceiling_holds_once_then_lands():
    """The edge keeps flying toward a target above the ceiling: one HOLD, no hand-back into the
    climb, LAND after hold_timeout_s, then landed and disarmed."""
    fs = FailsafeConfig(geofence_max_alt_m=3.0, hold_timeout_s=3.0)
    core = Core(fs)
    core.airborne_in_edge()
    core.fly_edge((0.0, 0.0, -5.0), 12.0)
    modes = [to for _, to, _ in core.transitions()]
    assert modes.count("HOLD") == 1, core.transitions()
    assert modes[modes.index("HOLD") :] == ["HOLD", "LAND", "LANDED", "DISARMED"], (
        core.transitions()
    )
    fs_log = core.log.topics["/vehicle/failsafe"]
    t_hold = next(m["t_vehicle_s"] for m in fs_log if m["to"] == "HOLD")
    t_land = next(m["t_vehicle_s"] for m in fs_log if m["to"] == "LAND")
    assert t_land - t_hold == pytest.approx(fs.hold_timeout_s, abs=0.01)
    assert "geofence" in next(m["cause"] for m in fs_log if m["to"] == "HOLD")
    z = -np.array(core.v.state[dynamics.POS][2])
    assert z < 0.05 and not core.v.armed


def test_after_a_fence_hold_an_edge_that_flies_back_inside_gets_control_back():
    """The same breach, but the edge's target comes back under the ceiling: one hand-back."""
    fs = FailsafeConfig(geofence_max_alt_m=3.0, hold_timeout_s=5.0)
    core = Core(fs)
    core.airborne_in_edge()
    core.fly_edge((0.0, 0.0, -5.0), 4.0)
    assert core.v.fs.mode is Mode.HOLD
    core.fly_edge((0.0, 0.0, -1.5), 4.0)
    modes = [to for _, to, _ in core.transitions()]
    assert modes[-2:] == ["HOLD", "EDGE"] and modes.count("HOLD") == 1, core.transitions()
