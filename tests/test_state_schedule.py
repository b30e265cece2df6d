"""The state-triggered schedule's pure parts: the step it plans for the next state and what it
prepares for it (results bit-identical to an unprepared step, the preparation really used), the
stamps it expects, when it polls for a state, the vehicle's wait for its physics step, and the
settings around it."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from configs.loader import ConfigError
from edge_controller.clock_sync import ClockSync
from edge_controller.estimator import DelayedStateEstimator, EstimatorConfig
from edge_controller.measurement import Measurement, measurement_of
from edge_controller.missions import Mission, MissionConfig
from edge_controller.mpc import Mpc
from edge_controller.schedulers import Flight, StepRunner
from edge_controller.settings import ControllerConfig
from edge_controller.state_scheduler import (
    SPIN_LATE_PRIOR_NS,
    SPIN_LEAD_MAX_NS,
    SPIN_LEAD_NS,
    SPIN_SPREAD_MAX_NS,
    SPIN_TAIL_NS,
    StateScheduler,
    next_stamp_ms,
    plan_for,
    spin_window,
)
from edge_controller.step import ControlStep
from edgempc.run_settings import check_flyable, resolve
from geometry.rotation import quat_to_euler
from mavlink_bridge.messages import Attitude, Inbound, LocalPositionNed
from vehicle_sim import dynamics
from vehicle_sim.inbound import apply_wait_ms
from vehicle_sim.params import VehicleParams
from vehicle_sim.realtime import STATE_GUARD_NS, STATE_SPIN_NS, wait_for_tick

PERIOD_MS = 20
D1_S, D_DOWN_S = 0.004, 0.003  # the delays the flown loop has (sim time)


def _control(enabled: bool) -> ControlStep:
    cfg = ControllerConfig(estimator=EstimatorConfig(enabled=enabled))
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, horizon=40, deadline_s=None))
    return ControlStep(
        cfg, Mpc(cfg.model, cfg.mpc), DelayedStateEstimator(cfg.model, cfg.estimator)
    )


def _telemetry(state: np.ndarray, stamp_ms: int) -> Measurement:
    roll, pitch, _ = quat_to_euler(state[dynamics.QUAT])
    p = LocalPositionNed(stamp_ms, tuple(state[dynamics.POS]), tuple(state[dynamics.VEL]))
    a = Attitude(stamp_ms, roll, pitch, 0.0)
    return measurement_of(Inbound(p, 1, 1, 0), Inbound(a, 1, 1, 0))


def _scheduler(control: ControlStep, mission: Mission) -> StateScheduler:
    runner = StepRunner(control.cfg, None, None, control, None, None, print, lambda: 0)
    runner.flight = Flight(mission, 0.0)
    sched = StateScheduler(runner, None, ClockSync(), threading.Event())
    sched.recent_d1_s.append(D1_S)
    return sched


@pytest.mark.parametrize("enabled", [True, False])
def test_a_prepared_step_is_the_unprepared_step(enabled):
    """Take-off and a piece of the circle through the truth model, two edges on the same states:
    one prepares each next step as the state schedule does, the other prepares nothing. Every
    command is bit-identical, and the preparation was used for every state it was made for
    (every seventh state is lost: the one prepared for it is not used, and nothing changes)."""
    plain, prepared = _control(enabled), _control(enabled)
    mission = Mission(MissionConfig("circle", "circle"), np.zeros(3), cut_s=2.0)
    sched = _scheduler(prepared, mission)
    params = VehicleParams()
    dt = 1.0 / params.physics_rate_hz
    state = dynamics.make_state()
    cmd = dynamics.AttitudeCmd((1.0, 0.0, 0.0, 0.0), 0.0)
    planned = lost = 0
    for k in range(1, 260):
        stamp = k * PERIOD_MS
        if k % 7 == 0:  # lost on the way: no step
            lost += 1
        else:
            m = _telemetry(state, stamp)
            plan = sched.plan
            if plan is None or plan.stamp_ms != stamp:
                plan = sched.plan_for(stamp, m)
            else:
                planned += 1
            outs = []
            for control in (plain, prepared):
                control.observe(m)
                out = control.step(m, plan.t_x0_vehicle_s, mission, 0.0)
                assert out.decision == "fly"
                t_apply = stamp / 1000 + D1_S + 0.001 + D_DOWN_S  # not the wall-time solve
                control.committed(out, 0, t_apply, seq=k, prev_step_ms=0.0)
                outs.append(out)
            a, b = outs
            for key in ("u", "x0", "q_ned", "thrust_norm", "t_ref_s"):
                np.testing.assert_array_equal(a.command[key], b.command[key], err_msg=key)
            cmd = dynamics.AttitudeCmd(tuple(a.q_ned), a.thrust_norm)
            sched.prepare(sched.plan_for(next_stamp_ms(stamp, 1000 / PERIOD_MS), m))
        for _ in range(round(PERIOD_MS / 1000 / dt)):
            state, _ = dynamics.step(state, cmd, params, dt)
    assert planned > 180 and lost > 30
    # (A state after a lost one may still ask for what was prepared: a hover's reference.)
    assert prepared.mpc.prepared_used >= planned
    assert plain.mpc.prepared_used == 0
    # It flew: the take-off climbed towards the hover point.
    assert -state[dynamics.POS][2] > 0.5


def test_plan_for_the_command_acts_after_the_delays():
    plan = plan_for(1240, (0.001, 0.002, 0.0005), t0_vehicle_s=0.24, compensation=True)
    assert plan.stamp_ms == 1240 and plan.d_down_s == 0.0005
    assert plan.t_x0_vehicle_s == pytest.approx(1.2435)
    assert plan.t_ref_s == pytest.approx(1.0035)
    # Without compensation the MPC starts from the state itself, and so does its reference.
    assert plan_for(1240, (0.001, 0.002, 0.0005), 0.24, False).t_ref_s == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("stamp_ms", "rate_hz", "expected"),
    [(1000, 50.0, 1020), (1000, 100.0, 1010), (1020, 40.0, 1045)],
)
def test_the_next_stamp_is_one_stream_period_on(stamp_ms, rate_hz, expected):
    assert next_stamp_ms(stamp_ms, rate_hz) == expected


@pytest.mark.parametrize(
    ("t_rx_s", "wait_ms"), [(0.0, 0.0), (0.0001, 0.7333), (0.00083, 0.00333), (1.0, 0.0)]
)
def test_a_command_waits_for_the_next_physics_step(t_rx_s, wait_ms):
    assert apply_wait_ms(t_rx_s, 1.0 / 1200.0) == pytest.approx(wait_ms, abs=1e-3)


def test_the_physics_step_is_well_below_the_loop_latency():
    """A command waits half a physics step on average: at the default rate, under 0.5 ms; and
    the default rate is a whole multiple of every control rate of the paper's tables."""
    rate = VehicleParams().physics_rate_hz
    assert 500.0 / rate < 0.5
    for control_hz in (20, 40, 50, 60, 80, 100):
        assert rate % control_hz == 0


def test_the_schedule_setting_and_its_errors():
    assert resolve().controller.schedule == "state"
    assert resolve(schedule="tick").controller.schedule == "tick"
    with pytest.raises(ConfigError, match="schedule must be one of"):
        resolve(schedule="sometimes")
    with pytest.raises(ConfigError, match="--lockstep steps on each state"):
        check_flyable(resolve(schedule="tick", lockstep=True))
    check_flyable(resolve(lockstep=True))  # the state schedule is what lockstep does


def test_recent_quantiles_are_numpys() -> None:
    """The window's median and 90th percentile, as the schedulers read them, equal numpy's
    (linear interpolation) while it fills and after it wraps."""
    from edge_controller.recent import Recent

    rng = np.random.default_rng(8)
    recent = Recent(25)
    assert np.isnan(recent.median())
    held: list[float] = []
    for v in rng.exponential(size=60):
        recent.append(v)
        held = (held + [float(v)])[-25:]
        assert recent.median() == pytest.approx(np.median(held), abs=1e-15)
        assert recent.quantile(0.9) == pytest.approx(np.percentile(held, 90), abs=1e-15)


def test_the_spin_window_spans_the_recent_arrivals_and_the_wake_up_before_them():
    """Tight arrivals (a quiet host) and sleeps that end 0.1 ms late: the window starts a
    wake-up's lateness and a margin before the earliest arrival expected, every recent arrival
    is inside it, and it ends soon after the late ones (a lost state is waited for asleep)."""
    rng = np.random.default_rng(3)
    offsets = rng.normal(0.0, 40_000.0, 25).astype(int)
    late = [100_000] * 25
    start, end = spin_window(10_000_000, offsets, late)
    assert all(start <= 10_000_000 + o <= end for o in offsets)
    assert start == 10_000_000 + int(np.percentile(offsets, 5)) - 100_000 - SPIN_LEAD_NS
    assert end - start < 1_000_000  # a spin of under a millisecond per state
    # Sleeps that end later (a busier host) start the spin earlier, up to a bound.
    start_busy, _ = spin_window(10_000_000, offsets, [600_000] * 25)
    assert start_busy == start - 500_000
    start_max, _ = spin_window(10_000_000, offsets, [5_000_000] * 25)
    assert start_max == 10_000_000 + int(np.percentile(offsets, 5)) - SPIN_LEAD_MAX_NS


def test_on_a_loaded_host_late_states_fall_outside_the_spin_window():
    """States spread over milliseconds (a loaded host): the window does not grow with them, so
    the late ones come outside it, and the scheduler stops spinning (it spins only while the
    states come inside their window)."""
    offsets = np.linspace(-500_000, 6_000_000, 25).astype(int)
    start, end = spin_window(0, offsets, [200_000] * 25)
    assert end - min(0, int(np.percentile(offsets, 5))) <= SPIN_SPREAD_MAX_NS + SPIN_TAIL_NS
    assert sum(not start <= o <= end for o in offsets) >= 15
    # Before any arrival is known: around the expected arrival alone.
    assert spin_window(0, [], []) == (-SPIN_LATE_PRIOR_NS - SPIN_LEAD_NS, SPIN_TAIL_NS)


def test_the_vehicle_polls_for_the_tick_that_sends_a_state_and_sleeps_otherwise():
    """Before a tick that sends a state the vehicle sleeps with its log writer at work, then
    without it, then polls, so the state leaves on its tick; other ticks are slept for."""
    tick = 10_000_000
    spin_from = tick - STATE_SPIN_NS
    assert wait_for_tick(0, tick, None) == (tick / 1e9, True)  # no state due: asleep
    assert wait_for_tick(0, tick, tick) == ((spin_from - STATE_GUARD_NS) / 1e9, True)
    assert wait_for_tick(spin_from - 10_000, tick, tick) == (10_000 / 1e9, False)
    assert wait_for_tick(spin_from, tick, tick) == (0.0, False)  # polls until the tick
    # A heartbeat due first ends the wait first.
    assert wait_for_tick(spin_from - 10_000, spin_from - 5_000, tick) == (5_000 / 1e9, False)
