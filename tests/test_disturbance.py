"""The offset-free pieces one at a time: the disturbed model in CasADi and numpy, the steady-state
target, both MPC solvers with the disturbance parameter, the estimator's disturbance states, the
vehicle's own hover-thrust estimate and the attitude gain of a vehicle that is not the model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_controller import disturbance as dist
from edge_controller.estimator import DelayedStateEstimator, EstimatorConfig
from edge_controller.model import NX, ModelParams, f_casadi, f_numpy, rk4_step_numpy
from edge_controller.mpc import Mpc
from edge_controller.mpc_problem import MpcSettings
from failsafe.hold_controller import HOVER_EST_EVERY, HoldParams, hold_command, hover_estimate_step
from geometry.rotation import euler_to_quat
from vehicle_sim import dynamics
from vehicle_sim.params import VehicleParams

MODEL = ModelParams()
D = np.array([0.9, 0.4, -0.3])  # a heavy vehicle in a breeze


def test_the_disturbed_model_is_the_same_in_casadi_and_numpy():
    f = f_casadi(MODEL, disturbance=True)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x, u = (
            rng.uniform(-0.5, 0.5, NX),
            np.array([rng.uniform(5, 15), *rng.uniform(-0.3, 0.3, 2)]),
        )
        d = np.array([rng.uniform(0.7, 1.3), *rng.uniform(-1, 1, 2)])
        np.testing.assert_allclose(
            np.array(f(x, u, d)).ravel(), f_numpy(x, u, MODEL, d), atol=1e-12
        )
    # Nominal d is the paper's model.
    np.testing.assert_array_equal(f_numpy(x, u, MODEL, (1.0, 0.0, 0.0)), f_numpy(x, u, MODEL))


def test_the_target_holds_the_vehicle_still_against_the_disturbance():
    u_s, roll, pitch = dist.targets(MODEL, D)
    x_s = np.zeros(NX)
    x_s[6], x_s[7] = roll, pitch
    np.testing.assert_allclose(f_numpy(x_s, u_s, MODEL, D), 0.0, atol=1e-12)
    u0, r0, p0 = dist.targets(MODEL, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(u0, MODEL.hover_input())
    assert r0 == 0.0 and p0 == 0.0
    assert dist.hover_thrust_estimate(0.5, np.array([0.5 / 0.56, 0, 0])) == pytest.approx(0.56)


def test_clipping_keeps_a_filter_upset_flyable():
    np.testing.assert_array_equal(dist.clipped(np.array([np.nan, 0, 0])), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(dist.clipped(np.array([9.0, -9.0, 9.0])), [1.6, -4.0, 4.0])


@pytest.mark.parametrize("solver", ["rti_hpipm", "opti_ipopt"])
def test_nominal_disturbance_solves_the_papers_problem(solver):
    n = 20
    s = MpcSettings(horizon=n, solver=solver)
    x0 = np.array([0.2, -0.1, 0.9, 0.1, 0.0, 0.05, 0.02, -0.01])
    x_ref = np.tile([0.0, 0.0, 1.0, 0, 0, 0, 0, 0], (n, 1))
    u_prev = np.array([9.9, 0.01, -0.02])
    plain = Mpc(MODEL, s).step(x0, x_ref, u_prev)
    with_d = Mpc(MODEL, s, disturbance=True).step(x0, x_ref, u_prev, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(with_d.u_plan, plain.u_plan, atol=1e-9)


@pytest.mark.parametrize("solver", ["rti_hpipm", "opti_ipopt"])
def test_at_the_reference_the_optimum_is_the_target_no_offset(solver):
    """Offset-free: at rest on the reference with the disturbance known, the MPC holds it there
    (its first input is the steady-state input, its plan stays on the reference)."""
    n = 20
    u_s, roll, pitch = dist.targets(MODEL, D)
    x0 = np.array([0.0, 0.0, 1.0, 0, 0, 0, roll, pitch])
    x_ref = np.tile([0.0, 0.0, 1.0, 0, 0, 0, 0, 0], (n, 1))
    mpc = Mpc(MODEL, MpcSettings(horizon=n, solver=solver, sqp_iterations=3), disturbance=True)
    res = mpc.step(x0, x_ref, u_s, D)
    np.testing.assert_allclose(res.u, u_s, atol=1e-6)
    np.testing.assert_allclose(res.x_plan[:, :3], np.tile([0.0, 0.0, 1.0], (n + 1, 1)), atol=1e-6)
    # The paper's MPC on the same vehicle drifts off (it predicts without the disturbance).
    paper = Mpc(MODEL, MpcSettings(horizon=n, solver=solver)).step(x0, x_ref, u_s)
    assert np.abs(paper.u - u_s).max() > 0.05


def test_rti_and_ipopt_agree_with_a_disturbance():
    n = 20
    x0 = np.array([0.3, 0.2, 0.8, 0.0, 0.4, 0.0, 0.02, -0.03])
    x_ref = np.tile([0.0, 0.0, 1.0, 0, 0, 0, 0, 0], (n, 1))
    u_prev = np.array([10.5, 0.01, -0.02])
    rti = Mpc(MODEL, MpcSettings(horizon=n, sqp_iterations=8), disturbance=True)
    ipopt = Mpc(MODEL, MpcSettings(horizon=n, solver="opti_ipopt"), disturbance=True)
    a, b = rti.step(x0, x_ref, u_prev, D), ipopt.step(x0, x_ref, u_prev, D)
    np.testing.assert_allclose(a.u_plan, b.u_plan, atol=1e-4)


def test_prepared_step_with_a_disturbance_equals_unprepared():
    n = 20
    s = MpcSettings(horizon=n, control_period_s=0.02)
    x_ref = np.tile([0.0, 0.0, 1.0, 0, 0, 0, 0, 0], (n, 1))
    x0 = np.array([0.1, 0.0, 0.95, 0, 0, 0, 0, 0])
    a, b = Mpc(MODEL, s, disturbance=True), Mpc(MODEL, s, disturbance=True)
    u = MODEL.hover_input()
    for mpc in (a, b):
        mpc.step(x0, x_ref, u, D)
    assert a.prepare(x_ref, u, D)
    ra, rb = a.step(x0, x_ref, u, D), b.step(x0, x_ref, u, D)
    assert a.prepared_used == 1
    np.testing.assert_array_equal(ra.u_plan, rb.u_plan)


def test_the_estimator_finds_a_thrust_scale_and_a_force():
    """A vehicle whose thrust is 0.9 of the model's, pushed by 0.3 m/s^2 north: measured every
    20 ms, commanded at hover; the disturbance estimate converges to the truth."""
    est = DelayedStateEstimator(MODEL, EstimatorConfig(), dist.DisturbanceConfig())
    assert est.nx == NX + 3
    truth = np.array([0.9, 0.3, 0.0])
    u = MODEL.hover_input()
    x = np.zeros(NX)
    est.add_command(0.0, u)
    for k in range(600):  # 12 s: the force's random walk is slow next to the white acceleration
        est.add_measurement(0.02 * k, x)
        for _ in range(4):
            x = rk4_step_numpy_d(x, u, truth, 0.005)
    assert np.all(np.abs(est.disturbance() - truth) <= [0.01, 0.03, 0.03]), est.disturbance()
    assert (est.disturbance_std() > 0).all()
    assert est.predict(12.0).shape == (NX,)
    plain = DelayedStateEstimator(MODEL, EstimatorConfig())
    assert plain.nx == NX
    np.testing.assert_array_equal(plain.disturbance(), [1.0, 0.0, 0.0])


def rk4_step_numpy_d(x, u, d, dt):
    k1 = f_numpy(x, u, MODEL, d)
    k2 = f_numpy(x + 0.5 * dt * k1, u, MODEL, d)
    k3 = f_numpy(x + 0.5 * dt * k2, u, MODEL, d)
    k4 = f_numpy(x + dt * k3, u, MODEL, d)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_rk4_helper_is_the_model_at_nominal():
    x, u = np.full(NX, 0.1), np.array([9.0, 0.1, -0.1])
    np.testing.assert_allclose(rk4_step_numpy_d(x, u, (1.0, 0.0, 0.0), 0.01),
                               rk4_step_numpy(x, u, MODEL, 0.01), atol=1e-15)  # fmt: skip


def _hold_flight(true_hover: float, learn: bool, seconds: float = 12.0) -> tuple[float, float]:
    """Hold at 5 m with the truth model; the hold flies the belief (learnt or fixed at 0.5).
    Returns (final belief, final height error m)."""
    vp = VehicleParams(hover_thrust=true_hover)
    hp = HoldParams()
    s = dynamics.hover_state(vp, p_ned=(0.0, 0.0, -5.0))
    belief = hp.hover_thrust
    prev = s
    for k in range(1, int(seconds * vp.physics_rate_hz) + 1):
        params = HoldParams(hover_thrust=belief)
        cmd = hold_command(s[dynamics.POS], s[dynamics.VEL], 0.0, (0.0, 0.0, -5.0), params)
        s, _ = dynamics.step(s, cmd, vp, vp.dt_s)
        if learn and k % HOVER_EST_EVERY == 0:
            dt = HOVER_EST_EVERY * vp.dt_s
            w, x, y, z = s[dynamics.QUAT]
            belief = hover_estimate_step(
                belief, 0.5 * (s[dynamics.THRUST] + prev[dynamics.THRUST]),
                w * w - x * x - y * y + z * z, -(s[dynamics.VZ] - prev[dynamics.VZ]) / dt, dt, hp,
            )  # fmt: skip
            prev = s
    return belief, float(-s[dynamics.PZ] - 5.0)


def test_the_vehicles_own_hover_estimate_removes_its_holds_offset():
    belief, err = _hold_flight(0.56, learn=True)
    assert belief == pytest.approx(0.56, abs=0.003) and abs(err) < 0.01
    _, err_fixed = _hold_flight(0.56, learn=False)
    assert abs(err_fixed) > 0.1  # believing 0.5, the P-only hold sags well below the target


def test_the_attitude_gain_scales_the_tilt_and_keeps_the_heading():
    """The tilt (body z from vertical) is scaled by the gain; the twist about z (the heading of
    the swing-twist split) is kept; gain 1 is the command as it was."""
    q = euler_to_quat(0.2, -0.1, 1.0)
    assert dynamics.unpack_cmd((q, 0.5))[0] == dynamics.unpack_cmd((q, 0.5), 1.0)[0]
    q_s, _ = dynamics.unpack_cmd((q, 0.5), 0.8)

    def tilt(qq):
        w, x, y, z = qq
        return math.acos(w * w - x * x - y * y + z * z)

    def twist(qq):
        return 2.0 * math.atan2(qq[3], qq[0])

    assert tilt(q_s) == pytest.approx(0.8 * tilt(q), rel=1e-9)
    assert twist(q_s) == pytest.approx(twist(q), abs=1e-12)
    assert np.linalg.norm(q_s) == pytest.approx(1.0, abs=1e-12)
