"""The vehicle core with the edge's plans, stepped directly (no socket, no wall clock): who may
send one, which are kept, RIDE_THROUGH flying the plan, and the bumpless hand-back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from failsafe.monitor import FailsafeConfig, Mode
from geometry import rotation
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import (
    CommandLong,
    Heartbeat,
    Inbound,
    SetAttitudeTarget,
    StatusText,
    TrajectoryWaypoints,
)
from vehicle_sim import dynamics, px4
from vehicle_sim.core import VehicleCore
from vehicle_sim.settings import VehicleConfig

EDGE, STRANGER, MAVSDK = (255, 191), (42, 1), (245, 190)
LEVEL = (1.0, 0.0, 0.0, 0.0)
ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))


class RecordingLog:
    def __init__(self) -> None:
        self.topics: dict[str, list[dict]] = {}

    def log(self, topic, payload, publish_time_ns, schema=None) -> None:
        self.topics.setdefault(topic, []).append(dict(payload))


def inbound(msg, sender=EDGE, signed=False) -> Inbound:
    return Inbound(msg, sender[0], sender[1], t_rx_ns=0, signed=signed)


def flying(cfg: VehicleConfig | None = None, **kw) -> tuple[VehicleCore, RecordingLog]:
    """Armed and hovering 1 m up under the edge's commands, a plan of hover kept."""
    log = RecordingLog()
    core = VehicleCore(cfg or VehicleConfig(), FailsafeConfig(), log_sink=log, **kw)
    core.step([(0.0, inbound(ARM, signed=True))])
    core.state[dynamics.PZ] = -1.0
    core.landed = False
    hover = core.cfg.params.hover_thrust
    for _ in range(100):
        if core.step_index % 8 == 0:
            send(core, hover, hover_plan(core))
        core.step()
    assert core.fs.mode is Mode.EDGE
    return core, log


def send(core, thrust, plan=None, signed=True):
    t = core.t_sim_s
    core.handle(t, inbound(SetAttitudeTarget(int(round(t * 1000)), LEVEL, thrust), signed=signed))
    if plan is not None:
        core.handle(t, inbound(plan, signed=signed))


def hover_plan(core, vel=(0.0, 0.0, 0.0), t0_s=None, **kw) -> TrajectoryWaypoints:
    # Where the command of this step acts: at its state's stamp (milliseconds) at the earliest.
    t0 = round(core.t_sim_s * 1000) / 1000 if t0_s is None else t0_s
    p0 = core.state[dynamics.POS]
    pos = tuple(tuple(p0 + np.array(vel) * 0.5 * k) for k in range(5))
    base = {
        "time_usec": int(round(t0 * 1e6)),
        "pos_ned_m": pos,
        "vel_ned_mps": (tuple(vel),) * 5,
        "acc_ned_mps2": ((0.0, 0.0, 0.0),) * 5,
        "yaw_rad": (0.0,) * 5,
    }
    return TrajectoryWaypoints(**(base | kw))


def test_the_edges_plan_is_kept_and_flown_when_its_commands_stop():
    core, log = flying()
    assert core.plan is not None and core.counters.plans_kept > 5
    # A last plan moving north at 0.5 m/s, then silence.
    send(core, core.cfg.params.hover_thrust, hover_plan(core, vel=(0.5, 0.0, 0.0)))
    x0 = core.state[dynamics.PX]
    while core.fs.mode is not Mode.RIDE_THROUGH:
        out = core.step()
    t_rt = core.t_sim_s
    # Shown at once, PX4-style: AUTO.MISSION (flying a stored path), critical; and said.
    (hb,) = [m for m in out.messages if isinstance(m, Heartbeat)]
    assert hb.custom_mode == px4.AUTO_MISSION and hb.system_status == mm.MAV_STATE_CRITICAL
    texts = [m.text for m in out.messages if isinstance(m, StatusText)]
    assert texts == ["EDGE->RIDE_THROUGH: no valid edge command for 0.25"]
    while core.t_sim_s < t_rt + 1.5:
        core.step()
        assert core.fs.mode is Mode.RIDE_THROUGH
    assert core.state[dynamics.PX] - x0 == pytest.approx(
        0.5 * (core.t_sim_s - t_rt + 0.25), abs=0.1
    )
    while core.fs.mode is Mode.RIDE_THROUGH:
        core.step()
    assert core.fs.mode is Mode.HOLD
    assert log.topics["/vehicle/failsafe"][-1]["cause"] == "plan ended without the edge"
    np.testing.assert_allclose(core.modes.hold_pos_ned, core.state[dynamics.POS], atol=0.01)


@pytest.mark.parametrize(
    "sender, signed, reason",
    [(STRANGER, True, "unknown_sender"), (MAVSDK, True, "plan_not_vehicle_clock"),
     (EDGE, False, "unsigned")],
)  # fmt: skip
def test_a_plan_from_a_stranger_or_unsigned_is_refused_and_the_edges_plan_stays(
    sender, signed, reason
):
    core, log = flying(signing=True)
    kept = core.plan
    bad = hover_plan(core, vel=(3.0, 0.0, 0.0))
    core.handle(core.t_sim_s, inbound(bad, sender, signed=signed))
    assert core.plan is kept
    refused = log.topics["/vehicle/refused"][-1]
    assert refused["reason"] == reason and refused["what"] == "TRAJECTORY_REPRESENTATION_WAYPOINTS"
    assert (refused["sysid"], refused["compid"]) == sender


def test_a_bad_plan_from_the_edge_drops_the_kept_one_and_a_late_one_does_not():
    core, _ = flying()
    late = hover_plan(core, t0_s=core.t_sim_s - 1.0)
    core.handle(core.t_sim_s, inbound(late))
    assert core.plan is not None and core.counters.refused["plan_older_than_command"] == 1
    nan = hover_plan(core, vel=(math.nan, 0.0, 0.0))
    core.handle(core.t_sim_s, inbound(nan))
    assert core.plan is None and core.counters.refused["plan_non_finite"] == 1
    # With no plan, a quiet link holds at once.
    while core.fs.mode is Mode.EDGE:
        core.step()
    assert core.fs.mode is Mode.HOLD


@pytest.mark.parametrize("controller", ["cascaded", "light_mpc"])
def test_the_hand_back_from_ride_through_is_bumpless(controller):
    core, log = flying(VehicleConfig(onboard_controller=controller))
    while core.fs.mode is not Mode.RIDE_THROUGH:
        core.step()
    for _ in range(40):
        core.step()
    hover = core.cfg.params.hover_thrust
    thrusts, modes = [], []
    target = 0.62  # the edge comes back asking for more thrust than the ride-through flies
    while core.fs.mode is not Mode.EDGE or core.modes.handback_start_s is not None:
        if core.step_index % 8 == 0:
            send(core, target, hover_plan(core))
        out = core.step()
        thrusts.append(out.applied[1])
        modes.append(core.fs.mode)
        assert core.t_sim_s < 10.0
    assert log.topics["/vehicle/failsafe"][-1]["from"] == "RIDE_THROUGH"
    assert thrusts[-1] == pytest.approx(target)
    # From the last step of RIDE_THROUGH on: no step into the edge's thrust, a blend over
    # handback_s of at most |edge - ride-through| / (handback_s / dt) a step.
    k = modes.index(Mode.EDGE) - 1
    blend = np.abs(np.diff(thrusts[k:]))
    assert abs(thrusts[k] - target) > 0.05  # there was a step to avoid
    assert blend.max() <= abs(target - hover) * core.dt_s / core.fs_cfg.handback_s + 0.002


def test_the_light_mpc_holds_a_point_a_metre_away_solving_at_its_rate():
    fs = FailsafeConfig(ride_through_max_s=0.0)  # HOLD at once: the light MPC's hold alone
    log = RecordingLog()
    core = VehicleCore(VehicleConfig(onboard_controller="light_mpc"), fs, log_sink=log)
    core.step([(0.0, inbound(ARM))])
    core.state[dynamics.PZ] = -1.0
    core.landed = False
    for _ in range(100):
        if core.step_index % 8 == 0:
            send(core, core.cfg.params.hover_thrust, signed=False)
        core.step()
    while core.fs.mode is not Mode.HOLD:
        core.step()
    goal = core.modes.hold_pos_ned + np.array([1.0, -0.5, -0.3])
    core.modes.hold_pos_ned = goal.copy()
    mpc = core.onboard_mpc
    solves0, t0 = mpc.solves, core.t_sim_s
    worst_tilt = 0.0
    while core.t_sim_s < t0 + 6.0:
        core.step()
        roll, pitch, _ = rotation.quat_to_euler(core.state[dynamics.QUAT])
        worst_tilt = max(worst_tilt, abs(roll), abs(pitch))
    np.testing.assert_allclose(core.state[dynamics.POS], goal, atol=0.05)
    assert np.linalg.norm(core.state[dynamics.VEL]) < 0.05
    assert worst_tilt <= core.cfg.hold.max_tilt_rad + 0.02
    assert mpc.solves - solves0 == pytest.approx(6.0 * mpc.params.rate_hz, abs=1)
    assert mpc.failures == 0
