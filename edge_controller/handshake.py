"""The PX4 handshake around a flight: wait for the vehicle, sync clocks, arm, request OFFBOARD
(after a pre-stream of idle setpoints), and at the end settle on the ground and disarm.

Deadlines are on the injected clock (`clock()`: CLOCK_MONOTONIC ns by default); waiting itself
is the inbox's poll on the endpoint.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable

from edge_controller.clock_sync import ClockSync
from edge_controller.measurement import VehicleInbox
from edge_controller.settings import ControllerConfig
from geometry import rotation
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_LOCAL_POSITION_NED,
    PX4_MAIN_MODE_OFFBOARD,
    CommandLong,
    Heartbeat,
    MavResult,
    SetAttitudeTarget,
    px4_main_mode,
)

# In lockstep the motors idle on the ground this long in vehicle time (else on our clock), s.
SETTLE_S = 0.3


# SET_MESSAGE_INTERVAL is asked this many times before it is given up: nothing but its ACK
# says it was taken, and at 30 % loss each way five tries all fail about 3 times in 100.
STREAM_REQUEST_TRIES = 12

# ATTITUDE_TARGET, the vehicle's echo of the command it applies, goes out at its telemetry rate
# in a datagram of its own right after each state, and the edge never reads it: asked down to
# this rate (Hz), a ground tool still sees it, and each state costs the edge one read, parse and
# wake-up fewer, and the vehicle one send (`python -m bench.fleet`: a fleet's edge is less busy).
ECHO_RATE_HZ = 5.0

# Dialling a listening vehicle: we speak first, this often, until it answers (s).
ANNOUNCE_S = 0.05

# Real time: a disarm refused as "in the air" is asked again this often, this many times.
DISARM_RETRY_S = 1.0
DISARM_TRIES = 4


class EdgeError(RuntimeError):
    """The edge cannot fly: no vehicle, no clock sync, arming refused... (message says which)."""


class CommandRefused(EdgeError):
    """The vehicle answered a command with a refusal (not silence)."""


class Handshake:
    def __init__(
        self,
        cfg: ControllerConfig,
        ep: MavEndpoint,
        inbox: VehicleInbox,
        sync: ClockSync,
        stop: threading.Event,
        lockstep: bool,
        progress: Callable[[str], None],
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.cfg, self.ep, self.inbox, self.sync, self.progress = cfg, ep, inbox, sync, progress
        self.stop, self.lockstep, self.clock = stop, lockstep, clock
        self.period_ns = int(round(1e9 / cfg.rate_hz))
        self.armed_ns: int | None = None  # when our arm command was accepted

    def connect(self, heard: Callable[[], bool] | None = None, sync_rounds: int = 10) -> None:
        """Heard (by default: a HEARTBEAT), clock-synced and with a full state: ready to arm.
        A take-over, in a hurry, syncs on fewer rounds: more come in flight."""
        inbox = self.inbox
        heard = heard or (lambda: inbox.heartbeat is not None)
        self.wait_for("HEARTBEAT", self._announcing(heard), self.cfg.heartbeat_timeout_s)
        self.sync_clock(sync_rounds)
        self.wait_for(
            "LOCAL_POSITION_NED and ATTITUDE",
            lambda: inbox.pos is not None and inbox.att is not None,
            3.0,
        )

    def request_state_stream(self, rate_hz: float) -> None:
        """LOCAL_POSITION_NED and ATTITUDE at `rate_hz`, by SET_MESSAGE_INTERVAL (as PX4 takes
        it): the state schedule steps on each one. A refusal is an EdgeError naming it."""
        for msg_id, name in ((MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED"),
                             (MSG_ID_ATTITUDE, "ATTITUDE")):  # fmt: skip
            self._stream_rate(msg_id, name, rate_hz)
        try:  # the echo's rate is ours to save, not a reason to give up the flight
            self._stream_rate(MSG_ID_ATTITUDE_TARGET, "ATTITUDE_TARGET", ECHO_RATE_HZ)
        except EdgeError as exc:
            self.progress(f"edge: {exc}; ATTITUDE_TARGET stays at the vehicle's rate")

    def _stream_rate(self, msg_id: int, name: str, rate_hz: float) -> None:
        self.command(
            MAV_CMD_SET_MESSAGE_INTERVAL,
            (float(msg_id), float(round(1e6 / rate_hz)), 0, 0, 0, 0, 0),
            f"{name} at {rate_hz:g} Hz (SET_MESSAGE_INTERVAL)",
            tries=STREAM_REQUEST_TRIES,
        )

    def arm_and_offboard(self) -> None:
        self.command(
            MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0), "arming",
            confirmed_by=lambda hb: hb.armed,
        )  # fmt: skip
        self.armed_ns = self.clock()
        self.request_offboard()

    def _announcing(self, heard: Callable[[], bool]) -> Callable[[], bool]:
        """`heard`, and meanwhile a TIMESYNC request every ANNOUNCE_S when we dial (udpout): a
        listening vehicle (udpin) knows no one until someone speaks, and takes the first valid
        (signed) sender as its peer. A listening edge has no one to say it to."""
        link = self.ep.link
        if self.lockstep or getattr(link, "peer_lock", None) is not None:
            return heard
        next_ns = [0]

        def check() -> bool:
            if heard():
                return True
            now = self.clock()
            if now >= next_ns[0]:
                next_ns[0] = now + int(ANNOUNCE_S * 1e9)
                self.ep.send(self.sync.request(now))
            return False

        return check

    def wait_for(self, what: str, ready: Callable[[], bool], timeout_s: float) -> None:
        deadline = self.clock() + int(timeout_s * 1e9)
        while not ready():
            if self.stop.is_set():
                raise EdgeError(f"stopped while waiting for {what}")
            if self.clock() > deadline:
                problem = self.ep.signing_problem()  # a key mismatch looks like silence
                raise EdgeError(
                    f"no {what} from system {self.cfg.target_system} within {timeout_s} s"
                    + (f": signing mismatch: {problem}" if problem else "")
                )
            self.inbox.pump(0.05)

    def sync_clock(self, rounds: int = 10) -> None:
        for _ in range(rounds):
            self.ep.send(self.sync.request(self.clock()))
            self.inbox.pump_until(self.clock() + 20_000_000, self.stop.is_set)
        # Disciplined: SYSTEM_TIME comes with each HEARTBEAT (1 Hz), within the same wait.
        what = "TIMESYNC reply" + (" and SYSTEM_TIME" if self.sync.source == "disciplined" else "")
        self.wait_for(what, lambda: self.sync.synced, 2.0)

    def command(
        self,
        command: int,
        params: tuple[float, ...],
        what: str,
        tries: int = 5,
        confirmed_by: Callable[[Heartbeat], bool] | None = None,
        while_waiting: Callable[[], None] | None = None,
    ) -> None:
        """COMMAND_LONG until its ACK. With `confirmed_by`, a HEARTBEAT sent after the first try
        that shows the command's effect (armed, disarmed, the mode) counts as done too: on a
        lossy link every ACK can be lost while the command itself got through (at 30 % loss
        each way a command and its ACK both get through half the time: five tries all fail
        for a few commands in a hundred). `while_waiting` runs every 50 ms meanwhile
        (setpoints that must keep streaming)."""
        inbox = self.inbox
        msg = CommandLong(command, params, self.cfg.target_system, self.cfg.target_component)
        t_first_ns = self.clock()
        for attempt in range(tries):
            inbox.acks.clear()
            self.ep.send(dataclasses.replace(msg, confirmation=attempt))
            deadline = self.clock() + 500_000_000
            while self.clock() < deadline and not self.stop.is_set():
                inbox.pump(0.05)
                if while_waiting is not None:
                    while_waiting()
                if (
                    confirmed_by is not None
                    and inbox.heartbeat_rx_ns > t_first_ns
                    and confirmed_by(inbox.heartbeat)
                ):
                    return
                for ack in inbox.acks:
                    if ack.command != command:
                        continue
                    if ack.result == MavResult.ACCEPTED:
                        return
                    name = MavResult(ack.result).name
                    raise CommandRefused(f"{what} refused by the vehicle: {name}")
        problem = self.ep.signing_problem()  # e.g. the vehicle refuses our unsigned commands
        hint = f": signing mismatch: {problem}" if problem else ""
        raise EdgeError(f"{what}: no COMMAND_ACK after {tries} tries{hint}")

    def _idle(self, stamp_ms: int) -> None:
        """Motors to idle, level, at our heading."""
        level_q = tuple(rotation.euler_to_quat(0.0, 0.0, self.cfg.yaw_ned_rad))
        self.ep.send(
            SetAttitudeTarget(
                stamp_ms,
                level_q,
                0.0,
                target_system=self.cfg.target_system,
                target_component=self.cfg.target_component,
            )
        )

    def request_offboard(self) -> None:
        """The PX4 offboard handshake: stream idle setpoints first, then ask for OFFBOARD with
        DO_SET_MODE and wait for its ACK. A vehicle that flies edge commands without it (ours
        does, for the sender it knows) accepts the request all the same."""
        if self.lockstep:
            return  # in lockstep nothing streams on the wall clock
        end = self.clock() + int(self.cfg.offboard_prestream_s * 1e9)
        while self.clock() < end and not self.stop.is_set():
            self._idle(self.inbox.pos.msg.time_boot_ms)
            self.inbox.pump_until(self.clock() + self.period_ns, self.stop.is_set)
        params = (
            float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(PX4_MAIN_MODE_OFFBOARD),
            0,
            0,
            0,
            0,
            0,
        )
        # The setpoints go on until the ACK: with that ACK lost, a retry half a second later
        # would find the vehicle timed out of its offboard setpoints, and be refused.
        self.command(
            MAV_CMD_DO_SET_MODE, params, "OFFBOARD mode",
            confirmed_by=lambda hb: px4_main_mode(hb.custom_mode) == PX4_MAIN_MODE_OFFBOARD,
            while_waiting=lambda: self._idle(self.inbox.pos.msg.time_boot_ms),
        )  # fmt: skip
        self.progress("edge: vehicle in OFFBOARD")

    def settle_and_disarm(self) -> None:
        """Motors to idle on the ground for SETTLE_S, then disarm (the vehicle refuses a disarm
        in the air). In lockstep the settling is counted in the vehicle's states, not on our
        clock, so that a run stays repeatable to the end."""
        inbox = self.inbox
        if self.lockstep:
            first = last = inbox.pos.msg.time_boot_ms
            self._idle(last)
            end = self.clock() + 10_000_000_000
            while last < first + SETTLE_S * 1000 and self.clock() < end and not self.stop.is_set():
                inbox.pump(0.05)
                stamp = inbox.pos.msg.time_boot_ms
                if stamp != last and inbox.att.msg.time_boot_ms == stamp:
                    last = stamp
                    self._idle(stamp)
        else:
            self._idle_for(SETTLE_S)
        for attempt in range(1 if self.lockstep else DISARM_TRIES):
            try:
                self.command(
                    MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 0, 0, 0, 0, 0, 0), "disarming",
                    confirmed_by=lambda hb: not hb.armed,
                )  # fmt: skip
                return
            except CommandRefused:
                if self.lockstep or attempt == DISARM_TRIES - 1:
                    raise
                # In the air by the vehicle's landing detector: its failsafe caught a link
                # fault during touchdown and holds just above the ground. Idling on hands
                # control back and lets it settle; then ask again.
                self._idle_for(DISARM_RETRY_S)

    def _idle_for(self, seconds: float) -> None:
        """Real time: idle setpoints each period for `seconds` on our clock."""
        inbox = self.inbox
        end = self.clock() + int(seconds * 1e9)
        while self.clock() < end and not self.stop.is_set():
            self._idle(inbox.pos.msg.time_boot_ms if inbox.pos else 0)
            inbox.pump_until(self.clock() + self.period_ns, self.stop.is_set)
