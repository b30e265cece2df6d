"""A lockstep flight through the pure steps alone: `ControlStep` (the edge) and `VehicleCore`
(the vehicle) called directly in sim time, with no endpoint, link, scheduler, runner, clock or
thread between them. Every message still goes as the project's Message dataclasses through
the real MAVLink codec (encode, decode: pure), so the wire's float32 rounding is the same.

The rules are lockstep's, restated here on purpose rather than imported, so that a test can pin
the wrappers (vehicle_sim/lockstep.py, edge_controller/schedulers.py LockstepScheduler,
edge_controller/handshake.py, edgempc/inprocess.py) against them:

    pre-flight: time stands still at 0; the edge hears the state of 0 (no noise) and arms
    at t_k:     physics to t_k, a command arriving at its effect time handled as it arrives
                d1 <- link model (None: the state is lost, nothing is awaited)
                the state of t_k - d1 (from the physics history) to the edge, with noise
                the edge: fuse it, step for t_state + d1 + d2 + d_down (their configured means),
                send the answer (a repeated stamp is not answered)
                the vehicle: messages before the answer handled at t_k; the answer takes
                effect at t_k + d2 + d_down (d_down <- link model); the rest waits for the
                next awaited state
    landed:     the edge idles the motors for SETTLE_S of vehicle states, then disarms

The injected clock is sim time (ns): the edge's receive and send stamps are the vehicle time.
What the wrappers do only to be fast is left out, so that a pin also holds that it changes no
result: the MPC's warm-up solve, its linearisation prepared ahead (`ControlStep.prepare`), and
the compiled physics period (the Python `dynamics.step`, through `VehicleCore.step`, is stepped
here; the compiled one agrees with it to rounding).
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from edge_controller.handshake import SETTLE_S
from edge_controller.measurement import Measurement, measurement_of
from edge_controller.missions import Mission
from edge_controller.node import build_control
from edge_controller.schedulers import plan_message
from edge_controller.step import ControlStep
from edgempc.run_settings import RunSettings
from geometry import rotation
from mavlink_bridge.codec import MavCodec
from mavlink_bridge.messages import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    Attitude,
    CommandAck,
    CommandLong,
    Inbound,
    LocalPositionNed,
    MavResult,
    Message,
    SetAttitudeTarget,
    TrajectoryWaypoints,
)
from mavlink_bridge.simulated_link import SimulatedLink
from vehicle_sim import dynamics
from vehicle_sim.core import Emission, VehicleCore


def as_logged(payload: dict[str, Any]) -> dict[str, Any]:
    """A record as a log reader gets it back (orjson, as runlog.writer writes: numpy natively,
    tuples as lists, NaN as null), taken now."""
    return orjson.loads(orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY))


class _Records:
    """The core's log sink: every record kept, as the log would hold it."""

    def __init__(self) -> None:
        self.topics: dict[str, list[dict]] = collections.defaultdict(list)

    def log(self, topic: str, payload: dict, publish_time_ns: int, schema: Any = None) -> None:
        self.topics[topic].append(as_logged(payload))


class _Wire:
    """One direction: frames encoded by the sender's codec, decoded by the receiver's."""

    def __init__(self, sender: MavCodec, receiver: MavCodec) -> None:
        self.sender, self.receiver = sender, receiver

    def carry(self, msgs: Sequence[Message], t_rx_ns: int) -> list[Inbound]:
        data = b"".join(self.sender.encode(m) for m in msgs)  # one datagram
        return self.receiver.decode_datagram(data, t_rx_ns)


@dataclass
class PureFlight:
    truth: list[dict]  # /vehicle/truth records
    commands: list[dict]  # /edge/command records
    decision: str  # the edge's last: "landed" (then settled and disarmed), "give_up"
    mission: Mission
    t0_vehicle_s: float
    core: VehicleCore
    control: ControlStep
    unanswered: int = 0  # states the edge did not answer (a repeated stamp)
    lost_states: int = 0  # states the link model lost
    vehicle_records: dict[str, list[dict]] = field(default_factory=dict)


def _telemetry(core: VehicleCore, t_s: float, state: np.ndarray, noisy: bool) -> list[Message]:
    """The vehicle's report of `state` (taken at t_s): position and attitude of one stamp."""
    stamp_ms = int(round(t_s * 1000))
    p, v, q = state[dynamics.POS], state[dynamics.VEL], state[dynamics.QUAT]
    if noisy:
        p, v, q = core.noise.apply(p, v, q)
    roll, pitch, yaw = rotation.quat_to_euler(q)
    return [
        LocalPositionNed(stamp_ms, tuple(p), tuple(v)),
        Attitude(stamp_ms, roll, pitch, yaw, tuple(state[dynamics.OMEGA])),
    ]


def _measurement(inbounds: list[Inbound]) -> Measurement:
    pos = next(i for i in inbounds if isinstance(i.msg, LocalPositionNed))
    att = next(i for i in inbounds if isinstance(i.msg, Attitude))
    m = measurement_of(pos, att)
    assert m is not None, "position and attitude of one stamp"
    return m


def fly_pure(settings: RunSettings, max_periods: int = 100_000) -> PureFlight:
    """Fly `settings` (a lockstep run's: link model, seed, mission) through the pure steps."""
    assert settings.signing_key is None, "signing is the endpoint's, not the steps'"
    ctrl, vcfg = settings.controller, settings.vehicle
    ns = lambda t_s: int(round(t_s * 1e9))  # noqa: E731  (the injected clock: sim time)

    # The edge: as EdgeNode builds it for lockstep (no deadline on the wall clock).
    control = build_control(ctrl, dataclasses.replace(ctrl.mpc, deadline_s=None))
    d1_e = settings.link.uplink.delay_ms / 1000.0  # what the edge expects: the means
    d2_s = settings.lockstep.d2_ms / 1000.0
    d_down_e = settings.link.downlink.delay_ms / 1000.0

    # The vehicle: its core, the link model in sim time, the physics history.
    records = _Records()
    core = VehicleCore(
        vcfg, settings.failsafe, log_sink=records, emission=Emission(streams=False, heartbeat=True)
    )
    link = SimulatedLink(settings.link)
    steps_per_period = round(core.p.physics_rate_hz / ctrl.rate_hz)
    history: collections.deque = collections.deque(maxlen=int(4 * core.p.physics_rate_hz))
    history.append((0.0, core.state.copy()))
    pending: list = []  # (t_effect_s, order, inbound): the answers in flight
    order = itertools.count()
    arrived: collections.deque[Inbound] = collections.deque()  # at the vehicle, not yet taken

    vehicle_codec = MavCodec(vcfg.system_id, vcfg.component_id)
    edge_codec = MavCodec(ctrl.system_id, ctrl.component_id)
    up, down = _Wire(vehicle_codec, edge_codec), _Wire(edge_codec, vehicle_codec)

    # ---- pre-flight: time stands still at 0 ----
    m0 = _measurement(up.carry(_telemetry(core, 0.0, core.state, noisy=False), ns(0.0)))
    control.observe(m0)
    arm = CommandLong(
        MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0),
        ctrl.target_system, ctrl.target_component,
    )  # fmt: skip
    # What the vehicle sends besides its states (replies, HEARTBEAT, STATUSTEXT) is nothing
    # the edge steps on: only the arming's ACK is read.
    (inbound,) = down.carry([arm], ns(0.0))
    ack = next(m for m in core.handle(0.0, inbound).messages if isinstance(m, CommandAck))
    assert ack.result == MavResult.ACCEPTED and core.armed, ack

    # Take-off from the state the edge has: the mission's start and its t0.
    mission = Mission(settings.mission, m0.z[:3].copy(), cut_s=settings.duration_cut_s)
    t0 = m0.t_vehicle_s
    commands: list[dict] = []
    flight = PureFlight([], commands, "fly", mission, t0, core, control)

    def target(stamp_ms: int, q: tuple, thrust: float) -> SetAttitudeTarget:
        return SetAttitudeTarget(
            stamp_ms, q, thrust, target_system=ctrl.target_system,
            target_component=ctrl.target_component,
        )  # fmt: skip

    level_q = tuple(rotation.euler_to_quat(0.0, 0.0, ctrl.yaw_ned_rad))
    last_stamp = None
    settle: list[int] | None = None  # [first, last] stamps idled on, once landed
    disarm_sent = False

    def send(msg: Message, t_ns: int) -> None:
        arrived.extend(down.carry([msg], t_ns))

    def disarm() -> CommandLong:
        return CommandLong(
            MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0, 0, 0, 0, 0, 0),
            ctrl.target_system, ctrl.target_component,
        )  # fmt: skip

    def edge_turn(m: Measurement, t_ns: int) -> None:
        """What the edge sends on hearing the state `m` (LockstepScheduler, then the
        handshake's settling once landed)."""
        nonlocal last_stamp, settle, disarm_sent
        if disarm_sent:
            return  # waiting for the disarm's answer
        stamp = m.time_boot_ms
        if settle is not None:
            if stamp == settle[1]:
                return
            settle[1] = stamp
            send(target(stamp, level_q, 0.0), t_ns)
            if stamp >= settle[0] + SETTLE_S * 1000:
                send(disarm(), t_ns)
                disarm_sent = True
            return
        if stamp in (last_stamp, 0):
            return
        last_stamp = stamp
        t_state = m.t_vehicle_s
        t_send_v = t_state + d1_e + d2_s  # when the vehicle's model says we answered
        out = control.step(m, t_send_v + d_down_e, mission, t0)
        flight.decision = out.decision
        if out.decision == "landed":
            settle = [stamp, stamp]
            send(target(stamp, level_q, 0.0), t_ns)
            return
        if out.decision == "give_up":
            return
        cmd = target(out.time_boot_ms, tuple(out.q_ned), out.thrust_norm)
        if out.plan is None:
            send(cmd, t_ns)
            seq = edge_codec.last_seq
        else:  # the plan in the command's datagram (StepRunner.run_step)
            arrived.extend(down.carry([cmd, plan_message(out.plan, ctrl.yaw_ned_rad)], t_ns))
            seq = (edge_codec.last_seq - 1) % 256
        control.committed(out, ns(t_send_v), t_send_v + d_down_e, seq, 0.0)
        commands.append(as_logged(out.command))

    # ---- the flight, one control period at a time ----
    for _ in range(max_periods):
        for _ in range(steps_per_period):  # physics to t_k
            t = core.t_sim_s
            while pending and pending[0][0] <= t + 1e-9:  # arrived by this step: handled
                t_effect, _, inbound = heapq.heappop(pending)
                core.handle(t_effect, inbound)
            core.step()
            history.append((core.t_sim_s, core.state.copy()))
            if not core.armed:
                break
        if not core.armed:
            break
        t_k = core.t_sim_s
        d1 = link.uplink_delay_s(t_k)
        if d1 is None:
            flight.lost_states += 1
            continue
        t_want = max(core.dt_s, t_k - d1)
        t_state, state = next(
            ((t, x) for t, x in reversed(history) if t <= t_want + 1e-9), history[0]
        )
        telemetry = _telemetry(core, t_state, state, noisy=True)
        m = _measurement(up.carry(telemetry, ns(t_k)))
        control.observe(m)
        edge_turn(m, ns(t_k))
        if flight.decision == "give_up":
            break
        # The vehicle takes the answer to the state it sent; what comes before it is handled
        # at t_k, what comes after waits for the next awaited state.
        answer = None
        while arrived and core.armed:
            inbound = arrived.popleft()
            msg = inbound.msg
            if isinstance(msg, SetAttitudeTarget) and msg.time_boot_ms == m.time_boot_ms:
                answer = inbound
                break
            core.handle(t_k, inbound)
        if not core.armed:
            break
        if answer is None:
            flight.unanswered += 1
            continue
        riders = [answer]  # the plan of its datagram goes and is lost with it
        while arrived and isinstance(arrived[0].msg, TrajectoryWaypoints):
            riders.append(arrived.popleft())
        d_down = link.downlink_delay_s(t_k + d2_s)
        if d_down is not None:
            for inbound in riders:
                heapq.heappush(pending, (t_k + d2_s + d_down, next(order), inbound))
    flight.truth = records.topics["/vehicle/truth"]
    flight.vehicle_records = dict(records.topics)
    return flight
