"""The vehicle core stepped directly: no socket, no wall clock. Messages are handed in as a
runner hands them (decoded, with their arrival time on the vehicle clock) and what comes out
is what a runner would send or log."""

from __future__ import annotations

import math
from collections import Counter

import pytest

from failsafe.monitor import FailsafeConfig, Mode
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import (
    Attitude,
    AttitudeTarget,
    CommandAck,
    CommandLong,
    ExtendedSysState,
    Heartbeat,
    HomePosition,
    Inbound,
    LocalPositionNed,
    MavResult,
    SetAttitudeTarget,
    SysStatus,
    Timesync,
)
from vehicle_sim.core import Emission, VehicleCore
from vehicle_sim.settings import VehicleConfig

EDGE, STRANGER = (255, 191), (42, 1)
LEVEL = (1.0, 0.0, 0.0, 0.0)
ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))


class RecordingLog:
    def __init__(self) -> None:
        self.topics: dict[str, list[dict]] = {}

    def log(self, topic, payload, publish_time_ns, schema=None) -> None:
        self.topics.setdefault(topic, []).append(dict(payload))


def make(fs_cfg: FailsafeConfig | None = None, **kw) -> tuple[VehicleCore, RecordingLog]:
    log = RecordingLog()
    return VehicleCore(VehicleConfig(), fs_cfg or FailsafeConfig(), log_sink=log, **kw), log


def inbound(msg, sender=EDGE) -> Inbound:
    return Inbound(msg, sender[0], sender[1], t_rx_ns=0)


def command(core: VehicleCore, thrust: float, q=LEVEL) -> Inbound:
    """The edge's command, stamped with the vehicle-clock time of the current state."""
    return inbound(SetAttitudeTarget(int(round(core.t_sim_s * 1000)), q, thrust))


def of(messages, cls) -> list:
    return [m for m in messages if isinstance(m, cls)]


def test_arming_is_acked_with_home_logged_and_taken_by_the_failsafe_on_the_next_step():
    core, log = make()
    out = core.handle(0.0, inbound(ARM))
    assert [(a.command, a.result) for a in of(out.messages, CommandAck)] == [
        (mm.MAV_CMD_COMPONENT_ARM_DISARM, MavResult.ACCEPTED)
    ]
    assert of(out.messages, HomePosition), "PX4 sends the new home on arming"
    assert core.armed and core.fs.mode is Mode.DISARMED  # decided on the next step
    assert log.topics["/vehicle/arming"] == [
        {"t_vehicle_s": 0.0, "event": "armed", "sysid": 255, "compid": 191, "force": False}
    ]
    step = core.step()
    assert [(t.old, t.new) for t in step.transitions] == [(Mode.DISARMED, Mode.IDLE)]
    assert core.fs.mode is Mode.IDLE and core.t_sim_s == pytest.approx(core.dt_s)
    assert of(step.messages, Heartbeat), "a mode change is announced at once"


def test_a_command_is_flown_from_the_next_step_and_logged_on_arrival():
    core, log = make()
    core.handle(0.0, inbound(ARM))
    core.step()  # armed -> IDLE, nothing flown yet
    assert core.applied_thrust == 0.0
    t_rx = core.t_sim_s + 0.001
    cmd = command(core, 0.6)
    core.handle(t_rx, cmd)
    assert core.applied_thrust == 0.0  # taken, not flown until the step
    out = core.step()
    assert out.applied == (LEVEL, 0.6) and core.fs.mode is Mode.EDGE
    rec = log.topics["/vehicle/command"][-1]
    assert rec["t_vehicle_s"] == t_rx and rec["thrust_norm"] == 0.6
    # State stamp -> applied, all on the vehicle clock.
    assert rec["L_total_ms"] == pytest.approx(t_rx * 1000 - cmd.msg.time_boot_ms)
    assert core.counters.commands_applied == 1


def test_step_takes_the_inbound_it_is_handed_before_the_physics():
    core, _ = make()
    core.step([(0.0, inbound(ARM))])
    assert core.fs.mode is Mode.IDLE
    out = core.step([(core.t_sim_s, command(core, 0.55))])
    assert out.applied == (LEVEL, 0.55)


def test_link_timeout_holds_on_the_vehicle_clock():
    fs = FailsafeConfig(link_timeout_s=0.25)
    core, log = make(fs)
    core.step([(0.0, inbound(ARM))])
    hover = core.cfg.params.hover_thrust
    for _ in range(400):  # 1 s of the edge climbing at 50 Hz, then silence
        if core.step_index % 8 == 0:
            core.handle(core.t_sim_s, command(core, min(1.0, hover + 0.05)))
        core.step()
    assert core.fs.mode is Mode.EDGE and not core.landed
    t_last = core.fs.last_cmd_s
    while core.fs.mode is Mode.EDGE and core.t_sim_s < 5.0:
        core.step()
    assert core.fs.mode is Mode.HOLD
    hold = log.topics["/vehicle/failsafe"][-1]
    assert hold["to"] == "HOLD" and "no valid edge command" in hold["cause"]
    # The first step whose time is past the timeout, counted on the vehicle clock.
    quiet_s = hold["t_vehicle_s"] - t_last
    assert fs.link_timeout_s < quiet_s <= fs.link_timeout_s + core.dt_s + 1e-12


def test_a_strangers_setpoint_is_refused_with_its_ids_and_flies_nothing():
    core, log = make()
    core.step([(0.0, inbound(ARM))])
    core.handle(core.t_sim_s, inbound(SetAttitudeTarget(0, LEVEL, 0.9), STRANGER))
    out = core.step()
    assert out.applied[1] == 0.0 and core.fs.mode is Mode.IDLE
    assert log.topics["/vehicle/refused"] == [
        {"t_vehicle_s": core.dt_s, "reason": "unknown_sender", "what": "SET_ATTITUDE_TARGET",
         "sysid": 42, "compid": 1, "signed": False}
    ]  # fmt: skip
    assert core.invalid_streak == 0, "a stranger does not count toward the edge's streak"


def test_a_nan_command_is_refused_and_the_vehicle_flies_on_finite():
    core, _ = make()
    core.step([(0.0, inbound(ARM))])
    core.step([(core.t_sim_s, command(core, 0.5))])
    core.handle(core.t_sim_s, command(core, math.nan))
    out = core.step()
    assert out.applied == (LEVEL, 0.5)
    assert core.counters.refused == {"non_finite": 1} and core.invalid_streak == 1


def test_telemetry_is_due_at_the_configured_rates_stamped_with_its_tick():
    core, log = make()
    sent = []
    for _ in range(round(core.p.physics_rate_hz)):  # one second of the vehicle clock
        out = core.step()
        sent += out.messages
        if out.state_stamp_ms is not None:
            assert out.state_stamp_ms == round(core.t_sim_s * 1000)
    cfg = core.cfg
    counts = Counter(type(m) for m in sent)
    assert counts[LocalPositionNed] == counts[Attitude] == cfg.telemetry_rate_hz
    assert counts[AttitudeTarget] == cfg.telemetry_rate_hz
    assert counts[SysStatus] == cfg.sys_status_rate_hz
    assert counts[ExtendedSysState] == cfg.extended_sys_state_rate_hz
    assert counts[Heartbeat] == 1  # the first decision's; the rest are the runner's (wall)
    assert len(log.topics["/vehicle/truth"]) == cfg.truth_log_rate_hz
    stamps = [m.time_boot_ms for m in of(sent, LocalPositionNed)]
    assert stamps == [20 * (i + 1) for i in range(50)]


def test_a_stream_switched_off_by_command_is_no_longer_due():
    core, _ = make()
    off = CommandLong(
        mm.MAV_CMD_SET_MESSAGE_INTERVAL, (mm.MSG_ID_ATTITUDE_TARGET, -1, 0, 0, 0, 0, 0)
    )
    assert of(core.handle(0.0, inbound(off)).messages, CommandAck)[0].result == MavResult.ACCEPTED
    sent = [m for _ in range(round(core.p.physics_rate_hz)) for m in core.step().messages]
    assert not of(sent, AttitudeTarget) and len(of(sent, LocalPositionNed)) == 50


def test_lockstep_emission_beats_on_sim_time_and_sends_no_streams():
    core, _ = make(emission=Emission(streams=False, heartbeat=True))
    n = round(2 * core.p.physics_rate_hz)  # two seconds
    per = round(core.p.physics_rate_hz / core.cfg.truth_log_rate_hz)
    outs = [core.step() for _ in range(n)]
    sent = [m for o in outs for m in o.messages]
    assert not of(sent, LocalPositionNed) and not of(sent, Attitude)
    assert len(of(sent, Heartbeat)) == 1 + 2  # the first decision's, then 1 Hz for 2 s
    assert sum(o.counters_due for o in outs) == 2
    due = core.emits_due(1, n)
    assert [k + 1 for k, d in enumerate(due) if d] == [
        k for k in range(1, n + 1) if k % per == 0
    ]  # truth at 100 Hz covers the rest


def test_timesync_is_echoed_with_the_arrival_time_on_the_vehicle_clock():
    core, _ = make()
    out = core.handle(1.25, inbound(Timesync(tc1_ns=0, ts1_ns=77), STRANGER))
    assert [(m.tc1_ns, m.ts1_ns) for m in out.messages] == [(1_250_000_000, 77)]


def test_the_state_stream_at_the_control_rate_on_request():
    """SET_MESSAGE_INTERVAL, as the state schedule asks it (and PX4 takes it): acknowledged,
    then LOCAL_POSITION_NED and ATTITUDE at 100 Hz, each pair of one stamp on one tick; a
    rate above the physics rate is refused and changes nothing."""
    core, _ = make()
    for msg_id in (mm.MSG_ID_LOCAL_POSITION_NED, mm.MSG_ID_ATTITUDE):
        ask = CommandLong(mm.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 10_000, 0, 0, 0, 0, 0))
        acks = of(core.handle(0.0, inbound(ask)).messages, CommandAck)
        assert [(a.command, a.result) for a in acks] == [
            (mm.MAV_CMD_SET_MESSAGE_INTERVAL, MavResult.ACCEPTED)
        ]
    too_fast = CommandLong(
        mm.MAV_CMD_SET_MESSAGE_INTERVAL, (mm.MSG_ID_ATTITUDE, 1e6 / 5000, 0, 0, 0, 0, 0)
    )
    assert of(core.handle(0.0, inbound(too_fast)).messages, CommandAck)[0].result == (
        MavResult.DENIED
    )
    outs = [core.step() for _ in range(round(core.p.physics_rate_hz))]  # one second
    sent = [m for o in outs for m in o.messages]
    pos, att = of(sent, LocalPositionNed), of(sent, Attitude)
    assert [p.time_boot_ms for p in pos] == [a.time_boot_ms for a in att]
    assert [p.time_boot_ms for p in pos] == [10 * (i + 1) for i in range(100)]
    assert len(of(sent, AttitudeTarget)) == core.cfg.telemetry_rate_hz  # the others unchanged


def test_the_state_first_then_the_rest_of_the_tick_is_what_the_tick_emits():
    """Real time sends a tick's state before the rest of it (state_messages, then
    emit_after_state): the same messages, draws and records as `emit`, the state first."""
    (a, log_a), (b, log_b) = make(), make()
    for core in (a, b):
        core.step([(0.0, inbound(ARM))])
    for _ in range(3 * 24):
        a_out = a.step()
        _, wind = b.begin_step()
        b.finish_physics(wind)
        state = b.state_messages(b.step_index)
        rest = b.emit_after_state(b.step_index)
        kinds = (LocalPositionNed, Attitude)
        first = of(a_out.messages, kinds)
        expected = first + [m for m in a_out.messages if not isinstance(m, kinds)]
        assert repr(state + rest.messages) == repr(expected)
        assert repr(state) == repr(first) and bool(state) == (a_out.state_stamp_ms is not None)
        assert [type(m) for m in state] in ([], [LocalPositionNed, Attitude])
    assert log_a.topics.keys() == log_b.topics.keys()
    assert repr(log_a.topics["/vehicle/truth"]) == repr(log_b.topics["/vehicle/truth"])
