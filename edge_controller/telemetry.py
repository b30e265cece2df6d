"""The edge's telemetry sink: records into the MCAP log and onto the bus, each behind its queue.

Writing here is a queue put (the log) or a bus publish: nothing waits on the disk. Received states
are kept and logged later (`flush_states`), once the command they lead to is out, because
publishing them on the bus costs an encode the control path should not pay for.
All `*_ns` stamps are this process's CLOCK_MONOTONIC.
"""

from __future__ import annotations

from collections.abc import Callable

from mavlink_bridge.messages import Heartbeat, Inbound
from runlog.schemas import FRAME_TRANSFORM, POSE_IN_FRAME, frame_transforms, pose_in_frame
from runlog.writer import McapLog, NullLog


def pose_time_s(pose: dict) -> float:
    return pose["timestamp"]["sec"] + pose["timestamp"]["nsec"] / 1e9


class Telemetry:
    def __init__(
        self,
        run_log: McapLog | NullLog,
        bus=None,
        bus_metadata: dict[str, dict[str, str]] | None = None,
    ) -> None:
        self.run_log = run_log
        self.bus = bus  # an edgempc.bus.EdgeBus, or None: the bus is never needed to fly
        self.bus_metadata = bus_metadata or {}
        self.start_event: dict | None = None  # re-sent on the bus for late recorders
        self._next_status_ns = 0
        self._next_meta_ns = 0
        self._next_tf_ns = 0  # /tf logged once a second (edge monotonic ns)
        self._last_hb_key: tuple | None = None
        # States received and not yet logged, with their d1 (ms) as it was on arrival.
        self._states_unlogged: list[tuple[Inbound, float | None]] = []

    def log(self, topic: str, payload: dict, publish_time_ns: int, schema=None) -> None:
        """Into the MCAP log only."""
        self.run_log.log(topic, payload, publish_time_ns=publish_time_ns, schema=schema)

    def record(self, topic: str, payload: dict, publish_time_ns: int) -> None:
        """Into the MCAP log, and onto the bus as edgempc/<vehicle>/<last part of topic>."""
        self.run_log.log(topic, payload, publish_time_ns, schema=None)
        if self.bus is not None:
            name = topic.rsplit("/", 1)[-1]
            # "mission" on the bus is the steering key: our mission events go beside it.
            self.bus.publish(
                "mission_event" if name == "mission" else name, payload, publish_time_ns
            )

    def state_received(self, inbound: Inbound, d1_ms: float | None) -> None:
        self._states_unlogged.append((inbound, d1_ms))

    def flush_states(self) -> None:
        """The states received since the last call, into the log (and onto the bus)."""
        for inbound, d1_ms in self._states_unlogged:
            msg = inbound.msg
            self.record(
                "/edge/state",
                {
                    "time_boot_ms": msg.time_boot_ms,
                    "t_rx_ns": inbound.t_rx_ns,
                    "pos_ned_m": msg.pos_ned_m,
                    "vel_ned_mps": msg.vel_ned_mps,
                    "d1_ms": d1_ms,
                },
                publish_time_ns=inbound.t_rx_ns,
            )
        self._states_unlogged.clear()

    def step_records(
        self,
        command: dict,
        pose: dict,
        prediction: dict | None,
        t_send_ns: int,
        t_state_rx_ns: int,
    ) -> None:
        """One control step's records: the command, the pose, and now and then the plan."""
        self.record("/edge/command", command, publish_time_ns=t_send_ns)
        self.log("/edge/pose", pose, t_state_rx_ns, schema=POSE_IN_FRAME)
        # The reference the step tracked, in the same frame (x_ref0: model frame, level).
        ref = pose_in_frame(pose_time_s(pose), "model", command["x_ref0"][:3], (1.0, 0, 0, 0))
        self.log("/edge/reference", ref, t_state_rx_ns, schema=POSE_IN_FRAME)
        if t_send_ns >= self._next_tf_ns:  # the frame tree, once a second
            self._next_tf_ns = t_send_ns + 1_000_000_000
            for tf in frame_transforms(pose_time_s(pose)):
                self.log("/tf", tf, t_state_rx_ns, schema=FRAME_TRANSFORM)
        if prediction is None:
            return
        self.log("/edge/prediction", prediction, t_send_ns)
        if self.bus is not None:
            # On the bus only the planned path: the whole plan is some 15 kB of JSON, and
            # encoding it holds the interpreter long enough to show in the control step.
            self.bus.publish(
                "prediction",
                {
                    "time_boot_ms": prediction["time_boot_ms"],
                    "dt_pred_s": prediction["dt_pred_s"],
                    "p_plan_m": prediction["x_plan"][:, :3].round(4),
                },
                t_send_ns,
            )

    def bus_tick(
        self, now_ns: int, status: Callable[[], dict], heartbeat: Heartbeat | None
    ) -> None:
        """Now and then: the run's settings (for a recorder that joins late), our status, and
        the vehicle's armed state and mode whenever they change."""
        bus = self.bus
        if bus is None:
            return
        if self.bus_metadata and now_ns >= self._next_meta_ns:
            # Settings for a recorder that joins late: `record` writes them as file metadata.
            self._next_meta_ns = now_ns + 5_000_000_000
            bus.publish("run", self.bus_metadata, now_ns)
            if self.start_event is not None:
                bus.publish("mission_event", self.start_event, now_ns)
        if now_ns >= self._next_status_ns:
            self._next_status_ns = now_ns + 200_000_000
            bus.set_status(status() | {"bus": bus.stats()})
        if heartbeat is not None:
            key = (heartbeat.armed, heartbeat.custom_mode, heartbeat.system_status)
            if key != self._last_hb_key:
                self._last_hb_key = key
                bus.publish(
                    "failsafe", {"armed": key[0], "custom_mode": key[1], "system_status": key[2]},
                    now_ns,
                )  # fmt: skip

    def poll_mission(self):
        """A mission sent to us over the bus, or None."""
        return None if self.bus is None else self.bus.poll_mission()
