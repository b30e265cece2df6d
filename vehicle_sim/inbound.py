"""How the vehicle core answers each message it is handed: the sender policy first, then
setpoints (validity and age by failsafe/commands.py), COMMAND_LONG / COMMAND_INT (dispatched by
vehicle_sim/commands.py), parameters (vehicle_sim/params_protocol.py) and clock sync.

A mixin of VehicleCore (vehicle_sim/core.py), split out so that each file has one job; it
overrides nothing. Replies are queued on the core's outbox, records go to its log sink, and
every time is the vehicle clock: `t_rx_s` is the arrival time the runner put on that clock.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from failsafe import commands as command_rules
from failsafe.monitor import FailsafeConfig, FailsafeState, Mode
from failsafe.senders import SenderPolicy, listed
from mavlink_bridge.messages import (
    CommandAck,
    CommandInt,
    CommandLong,
    FileTransfer,
    Inbound,
    MavResult,
    Message,
    MissionAck,
    MissionClearAll,
    MissionCount,
    MissionItem,
    MissionRequest,
    MissionRequestList,
    MissionSetCurrent,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    SetAttitudeTarget,
    Timesync,
)
from vehicle_sim import commands, dynamics, ftp, health, mission_protocol, modes, params_protocol
from vehicle_sim.commands import Outcome, accepted, denied
from vehicle_sim.px4 import Requested
from vehicle_sim.settings import VehicleConfig
from vehicle_sim.telemetry import VehicleCounters

log = logging.getLogger("edgempc.vehicle")
MAV_SEVERITY_WARNING = 4


def attitude_command(msg: SetAttitudeTarget) -> command_rules.AttitudeCommand:
    """The numbers of a SET_ATTITUDE_TARGET the failsafe's command rules read."""
    return command_rules.AttitudeCommand(
        msg.target_system,
        msg.target_component,
        msg.type_mask,
        msg.q_ned,
        msg.thrust_norm,
        msg.time_boot_ms / 1000.0,
    )


def apply_wait_ms(t_rx_s: float, dt_s: float) -> float:
    """How long a command that arrived at `t_rx_s` waits for the physics step that first flies
    it: the next one at or after its arrival on the grid of `dt_s` (vehicle clock, ms)."""
    k = math.ceil(t_rx_s / dt_s - 1e-9)  # a command on a tick is flown from that tick
    return max(0.0, k * dt_s - t_rx_s) * 1000.0


class InboundHandlers:
    """The handlers of VehicleCore. They use the core's state below and its t_sim_s, status,
    park_failsafe and home_position; nothing here is defined twice."""

    cfg: VehicleConfig
    fs_cfg: FailsafeConfig
    dt_s: float  # the physics step
    senders: SenderPolicy
    counters: VehicleCounters
    log: Any  # the core's log sink
    _out: list[Message]
    state: np.ndarray
    armed: bool
    landed: bool
    home_ned: np.ndarray
    failed_sensors: set[str]
    missions: mission_protocol.MissionStore
    fs: FailsafeState
    modes: modes.OnboardModes
    invalid_streak: int
    pending_cmd: tuple[tuple[float, ...], float, float] | None
    cmd_q: tuple[float, ...]
    cmd_thrust: float
    cmd_state_stamp_ms: int
    cmd_arrived: bool

    def handle_inbound(self, t_rx_s: float, inbound: Inbound) -> None:
        msg = inbound.msg
        match msg:
            case SetAttitudeTarget():
                self._on_attitude_target(msg, inbound, t_rx_s)
            case CommandLong():
                self._on_command(msg.command, msg.params, msg, inbound)
            case CommandInt():
                params = (*msg.params, float(msg.x), float(msg.y), msg.z)
                self._on_command(msg.command, params, msg, inbound)
            case ParamRequestList() | ParamRequestRead() | ParamSet():
                self._on_param(msg, inbound)
            case (
                MissionRequestList() | MissionRequest() | MissionCount() | MissionItem()
                | MissionClearAll() | MissionSetCurrent() | MissionAck()
            ):  # fmt: skip
                self._on_mission(msg, inbound)
            case FileTransfer() if self._ours(msg.target_system, msg.target_component):
                reply = ftp.nak(msg, (inbound.sysid, inbound.compid))
                if reply is not None:
                    self._out.append(reply)
            case Timesync() if msg.tc1_ns == 0:
                t_rx_ns = int(t_rx_s * 1e9)
                self._out.append(Timesync(tc1_ns=max(1, t_rx_ns), ts1_ns=msg.ts1_ns))
            case _:
                pass

    def _ours(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.cfg.system_id) and target_component in (
            0,
            self.cfg.component_id,
        )

    def _sender_refusal(self, inbound: Inbound, group: str = "setpoints") -> str | None:
        return self.senders.refusal(inbound.sysid, inbound.compid, inbound.signed, group)

    def _log_refusal(self, t_s: float, reason: str, inbound: Inbound, what: str) -> None:
        """Every refusal counted and logged with the sender's ids and what it asked for."""
        self.counters.refuse(reason)
        self.log.log(
            "/vehicle/refused",
            {
                "t_vehicle_s": t_s,
                "reason": reason,
                "what": what,
                "sysid": inbound.sysid,
                "compid": inbound.compid,
                "signed": inbound.signed,
            },
            publish_time_ns=int(t_s * 1e9),
        )

    # ---- setpoints ---------------------------------------------------------------------------
    def judge_attitude_target(
        self, msg: SetAttitudeTarget, inbound: Inbound, t_rx_s: float
    ) -> tuple[str | None, bool, bool]:
        """(why the command must be refused or None, sent by the edge, stamped on our clock).
        No side effects: lockstep also asks it ahead of time (vehicle_sim/lockstep.py)."""
        reason = self._sender_refusal(inbound)
        from_edge = reason is None
        if reason is None:
            reason = command_rules.attitude_refusal(
                attitude_command(msg), self.cfg.system_id, self.cfg.component_id
            )
        vehicle_clock = from_edge and listed(
            inbound.sysid, inbound.compid, self.cfg.vehicle_clock_senders
        )
        if reason is None and vehicle_clock:
            # Only senders that stamp with our clock can be checked for staleness; the rest
            # (MAVSDK: its own boot time) are guarded by the arrival-time link timeout alone.
            reason = command_rules.age_refusal(
                msg.time_boot_ms / 1000.0, t_rx_s, self.fs_cfg.max_command_age_s
            )
        if reason is None and not self.armed:
            reason = "disarmed"
        return reason, from_edge, vehicle_clock

    def flies_setpoints(self, vehicle_clock: bool) -> bool:
        return modes.flies_setpoints(self.modes.requested, vehicle_clock)

    def _on_attitude_target(self, msg: SetAttitudeTarget, inbound: Inbound, t_rx_s: float) -> None:
        reason, from_edge, vehicle_clock = self.judge_attitude_target(msg, inbound, t_rx_s)
        if reason is not None:
            if from_edge and reason != "disarmed":
                self.invalid_streak += 1
            self._log_refusal(t_rx_s, reason, inbound, "SET_ATTITUDE_TARGET")
            return
        self.invalid_streak = 0
        q = command_rules.unit_quaternion(msg.q_ned)
        self.pending_cmd = (q, float(msg.thrust_norm), t_rx_s)
        if not self.flies_setpoints(vehicle_clock):  # kept (for OFFBOARD), not flown
            self.counters.refuse("not_offboard")
            return
        self.cmd_q = q
        self.cmd_thrust = float(msg.thrust_norm)
        self.cmd_state_stamp_ms = msg.time_boot_ms
        self.cmd_arrived = True
        self.counters.commands_applied += 1
        self.log.log(
            "/vehicle/command",
            {
                "t_vehicle_s": t_rx_s,  # applied on arrival (used from the next physics step on)
                "t_rx_mono_ns": inbound.t_rx_ns,
                "seq": inbound.seq,
                # Which edge sent it, when signed (a standby signs with its own link id).
                "link_id": inbound.link_id,
                "state_stamp_ms": msg.time_boot_ms,
                "q_ned": self.cmd_q,
                "thrust_norm": self.cmd_thrust,
                # The whole loop on the vehicle's own clock: state stamp -> this command applied.
                "L_total_ms": t_rx_s * 1000.0 - msg.time_boot_ms if vehicle_clock else None,
                # Beside it: the wait from arrival to the physics step that first flies it.
                "L_apply_ms": apply_wait_ms(t_rx_s, self.dt_s),
            },
            publish_time_ns=int(t_rx_s * 1e9),
        )

    # ---- COMMAND_LONG / COMMAND_INT ----------------------------------------------------------
    def _on_command(
        self,
        command: int,
        params: tuple[float, ...],
        msg: CommandLong | CommandInt,
        inbound: Inbound,
    ) -> None:
        """One COMMAND_LONG/COMMAND_INT for us: exactly one COMMAND_ACK, then any reply."""
        if not self._ours(msg.target_system, msg.target_component):
            self.counters.refuse("wrong_target")  # another system's or component's
            return
        group = commands.command_group(command)
        refusal = None if group is None else self._sender_refusal(inbound, group)
        if refusal is not None:
            # Answered (a client must not wait out retries) but not announced: a STATUSTEXT per
            # stranger's command would let anyone flood the link with our replies.
            name = commands.command_name(command)
            self._log_refusal(self.t_sim_s, refusal, inbound, name)
            self._out.append(
                CommandAck(command, int(MavResult.DENIED), inbound.sysid, inbound.compid)
            )
            log.warning(
                "t=%.3f s refused %s from %d/%d: %s",
                self.t_sim_s, name, inbound.sysid, inbound.compid, refusal,
            )  # fmt: skip
            return
        outcome = commands.handle(self, command, params, (inbound.sysid, inbound.compid))
        if outcome.result is MavResult.UNSUPPORTED:
            self.counters.refuse("unsupported_command")
        elif outcome.result is not MavResult.ACCEPTED:
            self.counters.refuse("command_denied")
        self._out.append(CommandAck(command, int(outcome.result), inbound.sysid, inbound.compid))
        if outcome.reason:
            self.status(outcome.reason, MAV_SEVERITY_WARNING)
        self._out.extend(outcome.then)

    def arm_disarm(self, arm: bool, force: bool, sender: tuple[int, int]) -> Outcome:
        if arm:
            if not self.armed and not self.landed and not force:
                return denied("arm: not on the ground")
            prearm = health.prearm_refusal(self.failed_sensors, self.fs.mode)
            if not self.armed and prearm is not None and not force:
                return denied(prearm)  # as PX4: a failed pre-arm check refuses arming
            if not self.armed:
                self.home_ned = self.state[dynamics.POS].copy()
                self.armed = True
                self._log_arming("armed", sender, force)
                return accepted(self.home_position())  # PX4 sends the new home on arming
            return accepted()
        airborne = self.armed and not self.landed
        if airborne and not force:
            return denied("disarm: in the air (force needed)")  # never cut motors in flight
        if self.armed:
            self._log_arming("disarmed in flight" if airborne else "disarmed", sender, force)
        self.armed = False
        self.modes.requested = Requested.NONE
        if self.fs.mode is not Mode.DISARMED:  # the transition names who did it
            how = " (forced, in flight)" if airborne else ""
            self.park_failsafe(Mode.DISARMED, f"disarmed by {sender[0]}/{sender[1]}{how}")
        return accepted()

    def _log_arming(self, event: str, sender: tuple[int, int], force: bool) -> None:
        log.warning("t=%.3f s %s by %d/%d%s", self.t_sim_s, event, *sender, " (force)" * force)
        self.log.log(
            "/vehicle/arming",
            {"t_vehicle_s": self.t_sim_s, "event": event, "sysid": sender[0],
             "compid": sender[1], "force": force},
            publish_time_ns=int(self.t_sim_s * 1e9),
        )  # fmt: skip

    # ---- missions ------------------------------------------------------------------------------
    def _on_mission(self, msg: mission_protocol.MissionMessage, inbound: Inbound) -> None:
        """Reads answered for anyone (as on PX4); writes (upload, clear, set current) only
        for the senders the policy lets through, the rest answered MISSION_ACK(DENIED)."""
        if not self._ours(msg.target_system, msg.target_component):
            return
        sender = (inbound.sysid, inbound.compid)
        if mission_protocol.is_write(msg):
            refusal = self._sender_refusal(inbound, "missions")
            if refusal is not None:
                self._log_refusal(self.t_sim_s, refusal, inbound, type(msg).__name__)
                self._out.extend(mission_protocol.refused(msg, sender))
                return
        version = self.missions.version
        self._out.extend(mission_protocol.handle(self.missions, msg, sender))
        if self.missions.version != version:
            self.log.log(
                "/vehicle/mission",
                {"t_vehicle_s": self.t_sim_s, "items": len(self.missions.mission),
                 "sysid": sender[0], "compid": sender[1]},
                publish_time_ns=int(self.t_sim_s * 1e9),
            )  # fmt: skip

    # ---- parameters --------------------------------------------------------------------------
    def _on_param(
        self, msg: ParamRequestList | ParamRequestRead | ParamSet, inbound: Inbound
    ) -> None:
        if not self._ours(msg.target_system, msg.target_component):
            return
        settings = params_protocol.Settings(self.cfg, self.fs_cfg)
        write = isinstance(msg, ParamSet)
        refusal = self._sender_refusal(inbound, "parameters") if write else None
        if refusal is not None:
            # As for a refused value: the current one goes back, so the client sees no change.
            self._log_refusal(self.t_sim_s, refusal, inbound, f"PARAM_SET {msg.param_id}")
            self._out.extend(params_protocol.current_value(msg.param_id, settings))
            return
        new, replies = params_protocol.handle(msg, settings)
        if new is not settings:
            self.cfg, self.fs_cfg = new.vehicle, new.failsafe
            record: dict[str, Any] = {
                "t_vehicle_s": self.t_sim_s,
                "name": msg.param_id,
                "value": replies[0].value,
            }
            self.log.log("/vehicle/param_set", record, publish_time_ns=int(self.t_sim_s * 1e9))
        self._out.extend(replies)
