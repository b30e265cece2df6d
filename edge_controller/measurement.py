"""What the vehicle tells the edge: measurements (position + attitude of one stamp), heartbeat,
acks, timesync replies and status text, assembled from the endpoint's inbound messages.

The NED -> model conversion of a measured state happens here and nowhere else on the edge.
Clocks: `t_rx_ns` is this process's CLOCK_MONOTONIC (the kernel's receive stamp);
`time_boot_ms` and `t_vehicle_s` are the vehicle's clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_controller.clock_sync import ClockSync
from edge_controller.telemetry import Telemetry
from mavlink_bridge import frames
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import (
    Attitude,
    CommandAck,
    Heartbeat,
    Inbound,
    LocalPositionNed,
    StatusText,
    SystemTime,
    Timesync,
)


def _wall_minus_mono_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_REALTIME) - time.monotonic_ns()


@dataclass(frozen=True)
class Measurement:
    """The full state of one vehicle stamp, in the model frame."""

    time_boot_ms: int  # vehicle clock
    z: np.ndarray  # (8,) [px, py, pz, vx, vy, vz, roll, pitch], model frame (z up)
    t_rx_ns: int  # when its LOCAL_POSITION_NED arrived (CLOCK_MONOTONIC)

    @property
    def t_vehicle_s(self) -> float:
        return self.time_boot_ms / 1000.0


def measurement_of(pos: Inbound, att: Inbound) -> Measurement | None:
    """LOCAL_POSITION_NED and ATTITUDE of the same stamp as one measurement; None otherwise."""
    p, a = pos.msg, att.msg
    if p.time_boot_ms != a.time_boot_ms:
        return None
    z = frames.ned_state_to_model(
        np.asarray(p.pos_ned_m), np.asarray(p.vel_ned_mps), a.roll_rad, a.pitch_rad
    )
    return Measurement(p.time_boot_ms, z, pos.t_rx_ns)


class VehicleInbox:
    """Polls the endpoint and keeps the latest of everything the vehicle sent us.

    Each new measurement goes to `on_measurement` (the estimator); records go to the telemetry
    sink. Waiting is on the endpoint (real time); deadlines are on the injected clock.
    """

    def __init__(
        self,
        ep: MavEndpoint,
        target_system: int,
        sync: ClockSync,
        telemetry: Telemetry,
        on_measurement: Callable[[Measurement], None],
        progress: Callable[[str], None],
        clock: Callable[[], int] = time.monotonic_ns,
        wall_minus_mono_ns: Callable[[], int] | None = None,
    ) -> None:
        self.ep, self.target_system, self.sync = ep, target_system, sync
        self.telemetry, self.on_measurement, self.progress = telemetry, on_measurement, progress
        self.clock = clock
        # Our CLOCK_REALTIME - CLOCK_MONOTONIC (SYSTEM_TIME's wall time onto our clock).
        self.wall_minus_mono_ns = wall_minus_mono_ns or _wall_minus_mono_ns
        self.pos: Inbound | None = None  # the latest LOCAL_POSITION_NED
        self.att: Inbound | None = None  # the latest ATTITUDE
        self.measurement: Measurement | None = None  # the latest matched pair
        self.heartbeat: Heartbeat | None = None
        self.heartbeat_rx_ns = 0
        self.acks: list[CommandAck] = []

    def current(self) -> Measurement | None:
        """The measurement of the latest position, if its attitude has arrived too."""
        m = self.measurement
        if m is None or self.pos is None or m.time_boot_ms != self.pos.msg.time_boot_ms:
            return None
        if self.att.msg.time_boot_ms != m.time_boot_ms:
            return None
        return m

    def pump(self, timeout_s: float, spin_s: float = 0.0, idle: bool = True) -> None:
        """Take in what arrives within `timeout_s` (MavEndpoint.poll has `spin_s`, `idle`)."""
        # States of the previous poll are logged first: off the control path, before we wait.
        self.telemetry.flush_states()
        for inbound in self.ep.poll(max(0.0, timeout_s), spin_s, idle):
            if inbound.sysid == self.target_system:
                self.accept(inbound)

    def pump_until(self, deadline_ns: int, stopped: Callable[[], bool]) -> None:
        while not stopped():
            remaining = deadline_ns - self.clock()
            if remaining <= 0:
                return
            self.pump(remaining / 1e9)

    def accept(self, inbound: Inbound) -> None:
        msg = inbound.msg
        match msg:
            case LocalPositionNed():
                self.pos = inbound
                self.telemetry.state_received(inbound, self._d1_ms(inbound))
                self._match()
            case Attitude():
                self.att = inbound
                self._match()
            case Heartbeat():
                self.heartbeat = msg
                self.heartbeat_rx_ns = inbound.t_rx_ns
            case SystemTime():
                offset_ns = self.sync.on_system_time(msg, self.wall_minus_mono_ns())
                if offset_ns is not None:
                    self.telemetry.log(
                        "/edge/system_time",
                        {"time_boot_ms": msg.time_boot_ms, "offset_ms": offset_ns / 1e6},
                        inbound.t_rx_ns,
                    )
            case Timesync():
                sample = self.sync.on_reply(msg, inbound.t_rx_ns)
                if sample is not None:
                    self.telemetry.log(
                        "/edge/timesync",
                        {"rtt_ms": sample.rtt_ns / 1e6, "offset_ms": sample.offset_ns / 1e6},
                        inbound.t_rx_ns,
                    )
            case CommandAck():
                self.acks.append(msg)
            case StatusText():
                self.progress(f"vehicle: {msg.text}")
                self.telemetry.log(
                    "/edge/statustext",
                    {"severity": msg.severity, "text": msg.text},
                    inbound.t_rx_ns,
                )

    def _match(self) -> None:
        if self.pos is None or self.att is None:
            return
        m = measurement_of(self.pos, self.att)
        if m is not None:
            self.measurement = m
            self.on_measurement(m)

    def _d1_ms(self, inbound: Inbound) -> float | None:
        """How long the state took to arrive (ms), by the clock sync as it is now."""
        if not self.sync.synced:
            return None
        return (inbound.t_rx_ns - self.sync.to_edge_ns(inbound.msg.time_boot_ms / 1000)) / 1e6
