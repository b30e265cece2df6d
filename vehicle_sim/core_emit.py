"""What falls due on a physics tick of the simulated vehicle (telemetry streams, the truth
record, the 1 Hz counters, HEARTBEAT in lockstep) and when it next will: the part of
vehicle_sim/core.py's VehicleCore that emits on ticks, mixed into it. Ticks count physics
steps; a tick's state is the one after its step."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from failsafe.monitor import Transition
from geometry import rotation
from mavlink_bridge.messages import (
    MSG_ID_ATTITUDE,
    MSG_ID_LOCAL_POSITION_NED,
    Attitude,
    LocalPositionNed,
    Message,
)
from runlog.schemas import FRAME_TRANSFORM, frame_transforms
from vehicle_sim import dynamics, streams, telemetry
from vehicle_sim.modes import Cmd
from vehicle_sim.telemetry import NEVER


@dataclass
class StepOutput:
    """What one step (or one handled message) produced, for the runner to send or log."""

    messages: list[Message]  # to send, in order: replies, STATUSTEXT, HEARTBEAT, telemetry
    transitions: list[Transition]  # failsafe transitions taken
    applied: Cmd | None = None  # the command flown on the step (None: no physics step)
    state_stamp_ms: int | None = None  # a LOCAL_POSITION_NED of this stamp is in `messages`
    counters_due: bool = False  # the runner logs /vehicle/counters (it has the link's numbers)


class Emitter:
    """Mixed into VehicleCore: uses its state, rates, noise, log and output queue."""

    def emission_rates_hz(self) -> list[float]:
        """The rates of what `emit` sends or logs on ticks (streams, heartbeat, truth, counters)."""
        rates = [self.cfg.truth_log_rate_hz, 1.0]
        if self.emission.heartbeat:
            rates.insert(1, self.cfg.heartbeat_rate_hz)
        if self.emission.streams:
            rates += [self.stream_rate_hz(m) for m in streams.STREAMS]
        return rates

    def emits_due(self, k_first: int, n: int) -> list[bool]:
        """For ticks k_first .. k_first + n - 1: whether `emit` has anything due on it."""
        ks = np.arange(k_first, k_first + n, dtype=float)
        due = np.zeros(n, dtype=bool)
        for rate_hz in self.emission_rates_hz():
            due |= telemetry.rates_due(ks, rate_hz, self.p.physics_rate_hz)
        return due.tolist()

    def emit(self, k: int) -> StepOutput:
        """What falls due on tick k (the state is the one after step k): telemetry, truth."""
        state = self.state_messages(k)
        self._out.extend(state)
        out = self.emit_after_state(k)
        out.state_stamp_ms = state[0].time_boot_ms if state else None
        return out

    def state_due(self, k: int) -> bool:
        """Whether tick k sends the state (LOCAL_POSITION_NED): a runner wakes on time for it."""
        due = self.emission.streams and self.rate_due(
            k + self.stream_phase, self.stream_rate_hz(MSG_ID_LOCAL_POSITION_NED)
        )
        return bool(due)

    def state_messages(self, k: int) -> list[Message]:
        """The state of tick k if it is due: LOCAL_POSITION_NED, and ATTITUDE when due with it
        (one noise draw). What the edge flies on: a real-time runner sends it first, before
        the tick's other work (`emit_after_state`)."""
        if not self.state_due(k):
            return []
        s = self.state
        p, v, q = self.noise.apply(s[dynamics.POS], s[dynamics.VEL], s[dynamics.QUAT])
        self.last_estimate = (p, v, q)
        stamp = int(round(self.t_sim_s * 1000))
        out: list[Message] = [LocalPositionNed(stamp, tuple(p), tuple(v))]
        if self.rate_due(k + self.stream_phase, self.stream_rate_hz(MSG_ID_ATTITUDE)):
            roll, pitch, yaw = rotation.quat_to_euler(q)
            out.append(Attitude(stamp, roll, pitch, yaw, tuple(s[dynamics.OMEGA])))
        self.counters.telemetry_sent += 1
        return out

    def emit_after_state(self, k: int) -> StepOutput:
        """What else falls due on tick k (after `state_messages(k)`): the other streams, the
        truth record, HEARTBEAT (lockstep), with what the step's decisions had to say."""
        due = self.rate_due
        if self.emission.streams:
            self._other_streams_due(k)
        if due(k, self.cfg.truth_log_rate_hz):
            self.log_truth(self.truth_snapshot())
        if self.emission.heartbeat and due(k, self.cfg.heartbeat_rate_hz):
            self._out.append(self.beat())
        out = self.take_output()
        out.counters_due = due(k, 1.0)
        return out

    def rate_due(self, k: int, rate_hz: float) -> bool:
        return telemetry.rate_due(k, rate_hz, self.p.physics_rate_hz)

    def _other_streams_due(self, k: int) -> None:
        """The streams of tick k besides the state (`state_messages`)."""
        # ATTITUDE due with the position went with it (one noise draw); alone, it draws its own.
        attitude_due = self.rate_due(k + self.stream_phase, self.stream_rate_hz(MSG_ID_ATTITUDE))
        if attitude_due and not self.state_due(k):
            self._out.append(self.stream_message(MSG_ID_ATTITUDE))
        for msg_id in self.rates.due(k + self.stream_phase, self.cfg, self.stream_rate_override):
            if (msg := self.stream_message(msg_id)) is not None:
                self._out.append(msg)

    # ---- records ---------------------------------------------------------------------------
    def truth_snapshot(self) -> telemetry.TruthSnapshot:
        """What a truth record holds, taken now (it may be logged later)."""
        t_s = self.t_sim_s
        return (
            t_s, self.state, self.applied_thrust, self.landed, self.fs.mode.value,
            self.p.hover_thrust_at(t_s), self.hover.belief,
        )  # fmt: skip

    def log_truth(self, snapshot: telemetry.TruthSnapshot) -> None:
        for topic, payload, t_ns, schema in telemetry.truth_records(snapshot):
            self.log.log(topic, payload, publish_time_ns=t_ns, schema=schema)

    def log_counters(self, link: dict[str, Any]) -> None:
        t_ns = int(self.t_sim_s * 1e9)
        for tf in frame_transforms(self.t_sim_s):  # 1 Hz: a reader that seeks finds one
            self.log.log("/tf", tf, publish_time_ns=t_ns, schema=FRAME_TRANSFORM)
        self.log.log(
            "/vehicle/counters",
            telemetry.counters_record(self.t_sim_s, self.counters, link),
            publish_time_ns=int(self.t_sim_s * 1e9),
        )

    # ---- when something is next due (a runner that looks at a vehicle only then) ------------
    def due_ticks(self, k: int) -> tuple[int, int, int]:
        """After tick k was emitted: the first later tick on which `emit` has anything due
        besides the truth record (a stream, the counters, HEARTBEAT in lockstep), the first
        that sends the state, and the first that logs the truth record (NEVER: none)."""
        ph = self.stream_phase
        soonest = self._next_due("counters", k, 1.0, 0)
        if self.emission.heartbeat:
            soonest = min(soonest, self._next_due("heartbeat", k, self.cfg.heartbeat_rate_hz, 0))
        state = NEVER
        if self.emission.streams:
            state = self._next_due("state", k, self.stream_rate_hz(MSG_ID_LOCAL_POSITION_NED), ph)
            attitude = self._next_due("attitude", k, self.stream_rate_hz(MSG_ID_ATTITUDE), ph)
            others = self.rates.next_due()
            soonest = min(soonest, state, attitude, k + 1 if others is None else others - ph)
        return soonest, state, self.next_truth_tick(k)

    def next_truth_tick(self, k: int) -> int:
        return self._next_due("truth", k, self.cfg.truth_log_rate_hz, 0)

    def _next_due(self, key: str, k: int, rate_hz: float, phase: int) -> int:
        """`telemetry.next_due_tick` on the tick grid shifted by `phase`, remembered until
        that tick, the rate or the phase changes (asked again and again between two dues)."""
        hit = self._due_at.get(key)
        if hit is not None and hit[0] == rate_hz and hit[1] == phase and hit[3] <= k < hit[2]:
            return hit[2]
        t = telemetry.next_due_tick(k + phase, rate_hz, self.p.physics_rate_hz)
        t = NEVER if t is None else t - phase
        self._due_at[key] = (rate_hz, phase, t, k)
        return t
