"""The edge's pure control step: its command against the MPC called directly, its decisions at
their boundaries, its records' keys, and a whole short mission flown through it alone, closing
the loop through the truth model in sim time (no socket, no wall clock)."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from edge_controller.estimator import DelayedStateEstimator, EstimatorConfig
from edge_controller.measurement import Measurement, measurement_of
from edge_controller.missions import Mission, MissionConfig, load_mission
from edge_controller.mpc import Mpc
from edge_controller.settings import ControllerConfig
from edge_controller.step import (
    ControlStep,
    is_landed,
    is_overdue,
    phase_change,
    plan_switch,
)
from geometry.rotation import quat_to_euler
from mavlink_bridge import frames
from mavlink_bridge.messages import Attitude, Inbound, LocalPositionNed
from vehicle_sim import dynamics
from vehicle_sim.params import VehicleParams

COMMAND_KEYS = [
    "time_boot_ms", "t_mission_s", "phase", "u", "thrust_norm", "q_ned", "x0", "t_x0_vehicle_s",
    "t_ref_s", "u_prev", "x_ref0", "source", "status", "success", "iterations", "solve_ms",
    "d2_ms", "t_state_rx_ns", "t_send_ns", "seq", "prev_step_ms",
]  # fmt: skip


def _cfg(enabled: bool = True, horizon: int = 20) -> ControllerConfig:
    cfg = ControllerConfig(estimator=EstimatorConfig(enabled=enabled))
    # As in lockstep: sim time waits for the solver, so no deadline on wall time.
    mpc = dataclasses.replace(cfg.mpc, horizon=horizon, deadline_s=None)
    return dataclasses.replace(cfg, mpc=mpc)


def _control(cfg: ControllerConfig) -> ControlStep:
    return ControlStep(
        cfg, Mpc(cfg.model, cfg.mpc), DelayedStateEstimator(cfg.model, cfg.estimator)
    )


def _inbounds(stamp_ms: int, pos_ned, vel_ned, roll, pitch, t_rx_ns: int):
    pos = LocalPositionNed(stamp_ms, tuple(pos_ned), tuple(vel_ned))
    att = Attitude(stamp_ms, roll, pitch, 0.0)
    return Inbound(pos, 1, 1, t_rx_ns), Inbound(att, 1, 1, t_rx_ns)


def _measurement(stamp_ms: int, z_up_m: float = 1.0, vz_ned: float = 0.0) -> Measurement:
    pos, att = _inbounds(stamp_ms, (0.1, -0.2, -z_up_m), (0.3, 0.0, vz_ned), 0.02, -0.01, 123)
    return measurement_of(pos, att)


@pytest.fixture(scope="module")
def mission() -> Mission:
    return Mission(load_mission("circle"), np.zeros(3), cut_s=3.0)


def test_measurement_is_one_stamp_in_the_model_frame():
    pos, att = _inbounds(40, (1.0, 2.0, -3.0), (0.1, 0.2, -0.3), 0.05, 0.04, 7)
    m = measurement_of(pos, att)
    assert m.time_boot_ms == 40 and m.t_rx_ns == 7 and m.t_vehicle_s == 0.04
    np.testing.assert_array_equal(m.z, [1.0, -2.0, 3.0, 0.1, -0.2, 0.3, 0.05, -0.04])
    _, att_other = _inbounds(60, (0, 0, 0), (0, 0, 0), 0.0, 0.0, 8)
    assert measurement_of(pos, att_other) is None


@pytest.mark.parametrize("enabled", [False, True])
def test_command_is_the_mpcs_answer(mission, enabled):
    cfg = _cfg(enabled)
    control = _control(cfg)
    mpc = Mpc(cfg.model, cfg.mpc)
    est = DelayedStateEstimator(cfg.model, cfg.estimator)
    m = _measurement(5000)
    control.observe(m)
    est.add_measurement(m.t_vehicle_s, m.z)
    t0, t_x0 = 0.5, 5.012
    out = control.step(m, t_x0, mission, t0)

    # Without the estimator the step flies the measurement itself, at its own stamp.
    x0, t_x0_used = (est.predict(t_x0), t_x0) if enabled else (m.z, m.t_vehicle_s)
    x_ref = mission.state_reference(t_x0_used - t0 + cfg.mpc.reference_offsets_s())
    direct = mpc.step(x0, x_ref, cfg.model.hover_input())
    assert out.decision == "fly"
    np.testing.assert_array_equal(out.command["x0"], x0)
    np.testing.assert_array_equal(out.command["u"], direct.u)
    q, thrust = frames.model_input_to_attitude_target(direct.u, cfg.hover_thrust, cfg.yaw_ned_rad)
    np.testing.assert_array_equal(out.q_ned, q)
    assert out.thrust_norm == thrust
    assert out.command["t_x0_vehicle_s"] == t_x0_used
    assert out.command["t_ref_s"] == t_x0_used - t0
    assert out.command["t_mission_s"] == m.t_vehicle_s - t0


def test_records_keys_and_the_stamps_committed_fills_in(mission):
    cfg = _cfg(enabled=True)
    control = _control(cfg)
    outs = []
    for k in range(control.prediction_log_every):
        m = _measurement(4000 + 20 * k)
        control.observe(m)
        out = control.step(m, m.t_vehicle_s + 0.01, mission, 0.0)
        control.committed(out, t_send_ns=2_123 + k, t_apply_vehicle_s=m.t_vehicle_s + 0.01,
                          seq=k, prev_step_ms=1.5)  # fmt: skip
        outs.append(out)
    first, last = outs[0], outs[-1]
    assert list(first.command) == COMMAND_KEYS
    assert first.command["t_state_rx_ns"] == 123 and first.command["t_send_ns"] == 2_123
    assert first.command["d2_ms"] == (2_123 - 123) / 1e6
    assert first.command["seq"] == 0 and first.command["prev_step_ms"] == 1.5
    assert sorted(first.pose) == ["frame_id", "pose", "timestamp"]
    # The plan is logged every prediction_log_every steps, not in between.
    assert [o.prediction is not None for o in outs] == [False] * (len(outs) - 1) + [True]
    assert sorted(last.prediction) == ["dt_pred_s", "time_boot_ms", "u_plan", "x_plan", "x_ref"]
    # What was committed is the next step's previous input and the estimator's command.
    np.testing.assert_array_equal(control.u_prev, last.u_sent)
    np.testing.assert_array_equal(last.command["u_prev"], outs[-2].u_sent)


def test_phase_change_at_its_boundary(mission):
    t_hover = mission.config.takeoff_s
    assert phase_change(mission, 0.0, None) == "takeoff"
    assert phase_change(mission, np.nextafter(t_hover, 0.0), "takeoff") is None
    assert phase_change(mission, t_hover, "takeoff") == "hover"
    assert phase_change(mission, mission.t_traj_end_s, "trajectory") == "land"

    control = _control(_cfg(enabled=False))
    events = []
    for stamp_ms in (3980, 4000, 4020):
        out = control.step(_measurement(stamp_ms), stamp_ms / 1000, mission, 0.0)
        events.append(out.phase_event)
    assert events[0]["phase"] == "takeoff" and events[2] is None
    assert events[1] == {"event": "phase", "phase": "hover", "t_mission_s": 4.0,
                         "t_vehicle_s": 4.0}  # fmt: skip


def test_landing_and_giving_up_at_their_boundaries(mission):
    h = ControllerConfig().landed_height_m
    t_from = mission.t_land_end_s - 1.0
    z_low = np.zeros(8)
    z_low[2] = h / 2
    assert is_landed(mission, t_from, z_low, h)
    assert not is_landed(mission, np.nextafter(t_from, 0.0), z_low, h)
    z_high = z_low.copy()
    z_high[2] = h
    assert not is_landed(mission, t_from, z_high, h)
    z_sink = z_low.copy()
    z_sink[5] = -0.15
    assert not is_landed(mission, t_from, z_sink, h)
    t_late = mission.t_land_end_s + 10.0
    assert not is_overdue(mission, t_late) and is_overdue(mission, np.nextafter(t_late, 99.0))

    control = _control(_cfg(enabled=False))
    on_ground = _measurement(round(t_from * 1000) + 20, z_up_m=0.01)
    out = control.step(on_ground, on_ground.t_vehicle_s, mission, 0.0)
    assert out.decision == "landed" and out.command is None
    in_air = _measurement(round((t_late + 0.02) * 1000), z_up_m=0.5)
    out = control.step(in_air, in_air.t_vehicle_s, mission, 0.0)
    assert out.decision == "give_up" and out.command is None


def test_bus_mission_switch_not_in_takeoff(mission):
    cfg = load_mission("circle")
    ignored = plan_switch(cfg, _measurement(1000), mission, 0.0)
    assert ignored.mission is None and ignored.event == {"event": "switch_ignored",
                                                         "name": "circle"}  # fmt: skip
    m = _measurement(5000, z_up_m=1.0)
    switch = plan_switch(cfg, m, mission, 0.0)
    np.testing.assert_array_equal(switch.mission.start_m, m.z[:3] - [0.0, 0.0, cfg.takeoff_alt_m])
    assert switch.t0_vehicle_s == 5.0 - cfg.takeoff_s - (cfg.hover_s - 1.0)
    assert switch.mission.phase_at(5.0 - switch.t0_vehicle_s) == "hover"


def _telemetry(state: np.ndarray, t_s: float, t_rx_ns: int) -> Measurement:
    """What the vehicle reports of its truth state, as the edge assembles it."""
    roll, pitch, _ = quat_to_euler(state[dynamics.QUAT])
    stamp_ms = round(t_s * 1000)
    pos, att = _inbounds(stamp_ms, state[dynamics.POS], state[dynamics.VEL], roll, pitch, t_rx_ns)
    return measurement_of(pos, att)


def test_a_whole_mission_through_the_step_alone():
    """Take-off, hover, a 3 s piece of the circle and landing, in sim time: the command applies
    d2 + d_down after the state, as lockstep's link model has it."""
    cfg = _cfg(enabled=True, horizon=40)
    params = VehicleParams()
    control = _control(cfg)
    mission = Mission(MissionConfig("circle", "circle"), np.zeros(3), cut_s=3.0)
    period_ms, delay_s, physics_dt = 20, 0.010, 1.0 / 400.0
    clock_ns = 0  # the injected clock: sim time, in ns

    state = dynamics.make_state()
    cmd = dynamics.AttitudeCmd((1.0, 0.0, 0.0, 0.0), 0.0)
    errors, decision, k = [], "fly", 0
    while decision == "fly" and k < 2000:
        k += 1
        t_s = k * period_ms / 1000
        m = _telemetry(state, t_s, clock_ns)
        control.observe(m)
        out = control.step(m, t_s + delay_s, mission, 0.0)
        decision = out.decision
        t_m = t_s
        if mission.config.takeoff_s <= t_m < mission.t_traj_end_s:
            p_ref = mission.reference(t_m)[0][0]
            errors.append(np.linalg.norm(frames.ned_to_model_vec(state[dynamics.POS]) - p_ref))
        # The old command holds until the new one arrives, d2 + d_down later.
        for i in range(round(period_ms / 1000 / physics_dt)):
            if decision == "fly" and i == round(delay_s / physics_dt):
                cmd = dynamics.AttitudeCmd(tuple(out.q_ned), out.thrust_norm)
                control.committed(out, clock_ns, t_s + delay_s, seq=k, prev_step_ms=0.0)
            state, _ = dynamics.step(state, cmd, params, physics_dt)
            clock_ns += round(physics_dt * 1e9)

    assert decision == "landed", f"{decision} after {k} steps"
    assert mission.t_land_end_s - 1.0 <= k * period_ms / 1000 < mission.t_land_end_s + 2.0
    errors = np.asarray(errors)
    assert len(errors) >= 299
    # The real flights track within 0.25 m max / 0.10 m RMS; the twin model within millimetres.
    # Its largest error is where the cut circle stops dead, the rest is a few millimetres.
    assert errors.max() < 0.04, errors.max()
    assert np.sqrt(np.mean(errors**2)) < 0.01
    assert control.mpc.failures == 0


def test_warming_the_next_step_changes_none_of_its_numbers():
    """Two controls in one closed loop, prepared as the state schedule prepares them; one runs
    the next step's prediction and law dry before each state (`ControlStep.warm`, as the
    wait's spin does). Every command, state and plan is the other's, bit for bit."""
    cfg = _cfg(enabled=True, horizon=20)
    params = VehicleParams()
    mission = Mission(MissionConfig("circle", "circle"), np.zeros(3), cut_s=3.0)
    plain, warmed = _control(cfg), _control(cfg)
    period_s, delay_s, physics_dt = 0.02, 0.010, 1.0 / 400.0
    state = dynamics.make_state()
    for k in range(1, 300):  # take-off, hover, into the circle
        t_s = k * period_s
        m = _telemetry(state, t_s, 0)
        outs = []
        for c in (plain, warmed):
            if c is warmed and k > 1:
                assert c.mpc._solver._prepared is not None  # the law it warms is there
                c.warm(t_s + delay_s)
            c.observe(m)
            out = c.step(m, t_s + delay_s, mission, 0.0)
            c.committed(out, 0, t_s + delay_s, seq=k, prev_step_ms=0.0)
            c.prepare(mission, t_s + period_s + delay_s)
            c.estimator.prepare(t_s + period_s)
            outs.append(out)
        a, b = outs
        assert a.decision == b.decision == "fly"
        assert np.array_equal(a.u_sent, b.u_sent) and np.array_equal(a.work.x0, b.work.x0)
        assert np.array_equal(a.work.res.x_plan, b.work.res.x_plan)
        cmd = dynamics.AttitudeCmd(tuple(a.q_ned), a.thrust_norm)
        for _ in range(round(period_s / physics_dt)):
            state, _ = dynamics.step(state, cmd, params, physics_dt)
    for c in (plain, warmed):  # the preparations were used, and the law flew
        assert c.mpc._solver.prepared_used > 250 and c.mpc._solver.riccati_used > 250


def _imports(path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_the_step_reads_no_clock_and_the_edge_no_truth_model():
    root = Path(__file__).resolve().parents[1]
    step_imports = _imports(root / "edge_controller" / "step.py")
    assert not step_imports & {"time", "socket", "threading", "mavlink_bridge.endpoint"}
    for path in (root / "edge_controller").glob("*.py"):
        assert not any(n.split(".")[0] == "vehicle_sim" for n in _imports(path)), path
    for path in (root / "vehicle_sim").rglob("*.py"):
        assert not any(n.split(".")[0] == "edge_controller" for n in _imports(path)), path
