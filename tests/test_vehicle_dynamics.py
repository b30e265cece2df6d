"""Truth-model tests: equilibrium, ground contact, integration accuracy, the attitude cascade's
first-order equivalent (what the controller's model assumes), drag, and the disturbances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from geometry.rotation import GRAVITY_MPS2, euler_to_quat, quat_to_euler
from vehicle_sim.disturbances import SensorNoise, SensorNoiseConfig, WindConfig, WindModel
from vehicle_sim.dynamics import (
    OMEGA,
    POS,
    PZ,
    QUAT,
    STATE_DIM,
    THRUST,
    VEL,
    VX,
    VZ,
    AttitudeCmd,
    derivatives,
    hover_state,
    make_state,
    rollout,
    step,
    step_detailed,
    unpack_cmd,
)
from vehicle_sim.params import VehicleParams

P = VehicleParams()
LEVEL = euler_to_quat(0.0, 0.0, 0.0)
CONTROLLER_MODEL_TAU_S = 0.12  # the edge controller's default first-order attitude tau


# --- helpers --------------------------------------------------------------------------------------


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _rot(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _reference_derivatives(s, q_cmd, thrust_cmd, p: VehicleParams, wind):
    """Independent numpy restatement of the documented model, to check the float fast path."""
    v, q, om, thr = s[VEL], s[QUAT], s[OMEGA], s[THRUST]
    q_err = _quat_mul(q * np.array([1, -1, -1, -1]), q_cmd / np.linalg.norm(q_cmd))
    if q_err[0] < 0:
        q_err = -q_err
    tau = np.array([p.tau_att_s, p.tau_att_s, p.tau_att_yaw_s])
    lim = np.array([p.max_rate_roll_pitch_rad_s] * 2 + [p.max_rate_yaw_rad_s])
    om_cmd = np.clip(2 * q_err[1:] / tau, -lim, lim)
    t = thr * p.gravity_mps2 / p.hover_thrust
    acc = _rot(q) @ [0, 0, -t] + [0, 0, p.gravity_mps2] - np.array(p.drag_per_s) * (v - wind)
    q_dot = 0.5 * _quat_mul(q, np.concatenate([[0.0], om]))
    return np.concatenate(
        [
            v,
            acc,
            q_dot,
            (om_cmd - om) / p.tau_rate_s,
            [(np.clip(thrust_cmd, 0, 1) - thr) / p.tau_thrust_s],
        ]
    )


def _fit_first_order(t, y, amplitude):
    """Least-squares K, tau of y = K * amplitude * (1 - exp(-t / tau))."""
    res = least_squares(
        lambda x: x[0] * amplitude * (1 - np.exp(-t / x[1])) - y, [1.0, 0.1], xtol=1e-12
    )
    return res.x


# --- parameters ---------------------------------------------------------------------------------


def test_params_validate():
    with pytest.raises(ValueError):
        VehicleParams(physics_rate_hz=100.0)
    with pytest.raises(ValueError):
        VehicleParams(hover_thrust=0.0)
    with pytest.raises(ValueError):
        VehicleParams(drag_per_s=(0.1, -0.1, 0.2))
    with pytest.raises(ValueError):
        VehicleParams(tau_rate_s=0.0)
    VehicleParams(physics_rate_hz=200.0)  # the lowest accepted rate


def test_tau_model_matches_controller_default():
    assert P.tau_model_s == pytest.approx(CONTROLLER_MODEL_TAU_S, rel=0.02)


# --- derivative correctness ---------------------------------------------------------------------


def test_derivative_matches_numpy_reference():
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.normal(size=4)
        s = make_state(rng.normal(size=3), rng.normal(size=3) * 3, q, rng.normal(size=3) * 2)
        s[THRUST] = rng.uniform(0, 1)
        q_cmd = rng.normal(size=4) * rng.uniform(0.5, 2)  # not unit: must be normalised
        thr = rng.uniform(-0.2, 1.2)  # out of range: must be clipped
        wind = rng.normal(size=3) * 2
        got = derivatives(s, AttitudeCmd(q_cmd, thr), P, wind)
        want = _reference_derivatives(s, q_cmd, thr, P, wind)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_nose_down_accelerates_north_right_roll_accelerates_east():
    # NED/FRD: negative pitch is nose down, which tilts thrust forward (north at yaw 0).
    s = hover_state(P, yaw_rad=0.0)
    s[QUAT] = euler_to_quat(0.0, -0.2, 0.0)
    assert derivatives(s, (s[QUAT], P.hover_thrust), P)[VX] > 0
    s[QUAT] = euler_to_quat(0.2, 0.0, 0.0)
    assert derivatives(s, (s[QUAT], P.hover_thrust), P)[VX + 1] > 0
    # Facing east (yaw +90 deg), nose down accelerates east.
    s[QUAT] = euler_to_quat(0.0, -0.2, math.pi / 2)
    d = derivatives(s, (s[QUAT], P.hover_thrust), P)
    assert d[VX + 1] > 0 and abs(d[VX]) < 1e-12


def test_step_is_pure():
    s = hover_state(P)
    s[VX] = 1.0
    before = s.copy()
    q_cmd = euler_to_quat(0.1, 0.0, 0.0)
    q_before = q_cmd.copy()
    new, _ = step(s, AttitudeCmd(q_cmd, 0.6), P, P.dt_s)
    np.testing.assert_array_equal(s, before)
    np.testing.assert_array_equal(q_cmd, q_before)
    assert new is not s and new.shape == (STATE_DIM,)
    again, _ = step(before, AttitudeCmd(q_before, 0.6), P, P.dt_s)
    np.testing.assert_array_equal(new, again)


# --- equilibrium and ground ---------------------------------------------------------------------


def test_hover_equilibrium_holds_within_1mm_over_5s():
    s0 = hover_state(P, (1.0, 2.0, -3.0), yaw_rad=0.7)
    states, landed = rollout(s0, AttitudeCmd(s0[QUAT], P.hover_thrust), P, 5.0)
    assert np.max(np.linalg.norm(states[:, POS] - s0[POS], axis=1)) < 1e-3
    assert np.max(np.abs(states[:, QUAT] - s0[QUAT])) < 1e-9
    assert not landed.any()


def test_free_fall_hits_ground_and_stays_landed():
    h = 2.0
    s = make_state(p_ned=(0.0, 0.0, -h), thrust_norm=0.0)
    cmd = AttitudeCmd(LEVEL, 0.0)
    touchdown_step, touchdown_speed = None, 0.0
    for i in range(int(2.0 * P.physics_rate_hz)):
        s, landed, v_td = step_detailed(s, cmd, P, P.dt_s)
        assert s[PZ] <= 0.0, "never below ground"
        if touchdown_step is None and v_td > 0:
            touchdown_step, touchdown_speed = i + 1, v_td
        if touchdown_step is not None:
            assert landed and s[PZ] == 0.0
            np.testing.assert_array_equal(s[VEL], 0.0)
            np.testing.assert_array_equal(s[OMEGA], 0.0)
    assert touchdown_step is not None
    # Drag (0.2/s) slows the fall only slightly: within 5 % of the vacuum values.
    t_vacuum = math.sqrt(2 * h / GRAVITY_MPS2)
    assert touchdown_step * P.dt_s == pytest.approx(t_vacuum, rel=0.05)
    assert touchdown_speed == pytest.approx(math.sqrt(2 * GRAVITY_MPS2 * h), rel=0.05)


def test_landed_vehicle_sits_level_and_ignores_attitude_command():
    s = make_state(p_ned=(3.0, 4.0, 0.0), q=euler_to_quat(0.0, 0.0, 1.0))
    cmd = AttitudeCmd(euler_to_quat(0.4, -0.3, 1.0), 0.4)  # below hover: stays down
    states, landed = rollout(s, cmd, P, 2.0)
    assert landed[1:].all()
    np.testing.assert_array_equal(states[:, PZ], 0.0)
    np.testing.assert_array_equal(states[:, :2], np.tile([3.0, 4.0], (len(states), 1)))
    roll, pitch, yaw = quat_to_euler(states[-1, QUAT])
    assert roll == 0.0 and pitch == 0.0 and yaw == pytest.approx(1.0, abs=1e-12)
    assert states[-1, THRUST] == pytest.approx(0.4, abs=1e-6)  # the rotors still spin up


def test_liftoff_when_thrust_exceeds_weight():
    s = make_state(thrust_norm=0.0)
    states, landed = rollout(s, AttitudeCmd(LEVEL, 0.6), P, 1.0)
    assert landed[1]  # thrust lag: still below weight just after the command
    assert not landed[-1]
    assert states[-1, PZ] < -0.5  # climbing: (0.6/0.5 - 1) g ~ 2 m/s^2 minus drag
    assert np.all(states[:, PZ] <= 0.0)


# --- integration accuracy -----------------------------------------------------------------------


def _manoeuvre():
    s0 = hover_state(P, (0.0, 0.0, -20.0))
    s0[VX] = 1.0
    cmd = AttitudeCmd(euler_to_quat(0.25, -0.15, 0.4), 0.6)
    return s0, cmd, np.array([1.0, -0.5, 0.2])


def test_rk4_matches_solve_ivp():
    s0, cmd, wind = _manoeuvre()
    states, _ = rollout(s0, cmd, P, 1.0, wind)
    ref = solve_ivp(
        lambda _t, x: derivatives(x, cmd, P, wind),
        (0.0, 1.0),
        s0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
    )
    assert ref.success
    assert np.max(np.abs(states[-1] - ref.y[:, -1])) < 1e-6


def test_rk4_fourth_order_convergence():
    s0, cmd, wind = _manoeuvre()

    def final(rate_hz):
        p = VehicleParams(physics_rate_hz=rate_hz)
        return rollout(s0, cmd, p, 1.0, wind)[0][-1]

    x200, x400, x800 = final(200.0), final(400.0), final(800.0)
    ratio = np.max(np.abs(x200 - x400)) / np.max(np.abs(x400 - x800))
    assert 10.0 < ratio < 24.0  # 2^4 = 16 for a 4th-order method


# --- attitude response vs the controller's first-order model -------------------------------------


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("amplitude", [0.1, -0.1])
def test_attitude_step_fits_first_order_model(axis, amplitude):
    euler = [0.0, 0.0, 0.3]
    s0 = hover_state(P, (0.0, 0.0, -50.0), yaw_rad=euler[2])
    euler[axis] = amplitude
    states, _ = rollout(s0, AttitudeCmd(euler_to_quat(*euler), P.hover_thrust), P, 1.0)
    y = np.array([quat_to_euler(q)[axis] for q in states[:, QUAT]])
    t = np.arange(len(y)) * P.dt_s
    k, tau = _fit_first_order(t, y, amplitude)
    assert k == pytest.approx(1.0, rel=0.05)
    assert tau == pytest.approx(P.tau_model_s, rel=0.15)
    assert tau == pytest.approx(CONTROLLER_MODEL_TAU_S, rel=0.15)
    assert y[-1] == pytest.approx(amplitude, abs=1e-3)  # true DC gain 1


def test_attitude_fit_is_not_trivially_satisfied():
    # A much slower attitude loop must fail the same check: the fit really measures tau.
    p = VehicleParams(tau_att_s=0.25, tau_rate_s=0.05)
    s0 = hover_state(p, (0.0, 0.0, -50.0))
    states, _ = rollout(s0, AttitudeCmd(euler_to_quat(0.1, 0.0, 0.0), p.hover_thrust), p, 1.0)
    y = np.array([quat_to_euler(q)[0] for q in states[:, QUAT]])
    _, tau = _fit_first_order(np.arange(len(y)) * p.dt_s, y, 0.1)
    assert abs(tau - CONTROLLER_MODEL_TAU_S) > 0.15 * CONTROLLER_MODEL_TAU_S


def test_yaw_command_tracked():
    s0 = hover_state(P, (0.0, 0.0, -50.0), yaw_rad=0.0)
    states, _ = rollout(s0, AttitudeCmd(euler_to_quat(0.0, 0.0, 1.0), P.hover_thrust), P, 3.0)
    yaws = np.array([quat_to_euler(q)[2] for q in states[:, QUAT]])
    assert yaws[-1] == pytest.approx(1.0, abs=0.01)
    assert np.all(yaws <= 1.0 + 0.01)  # no overshoot to speak of
    # Yaw is the slow axis: after one roll/pitch tau it has barely started.
    assert yaws[int(0.12 * P.physics_rate_hz)] < 0.5


def test_yaw_takes_the_short_way_across_pi():
    s0 = hover_state(P, (0.0, 0.0, -50.0), yaw_rad=3.0)
    states, _ = rollout(s0, AttitudeCmd(euler_to_quat(0.0, 0.0, -3.0), P.hover_thrust), P, 3.0)
    yaws = np.array([quat_to_euler(q)[2] for q in states[:, QUAT]])
    assert np.all(np.abs(yaws) > 2.9)  # went through +-pi, never back through 0
    assert yaws[-1] == pytest.approx(-3.0, abs=0.01)


def test_body_rates_are_limited():
    s0 = hover_state(P, (0.0, 0.0, -50.0))
    states, _ = rollout(s0, AttitudeCmd(euler_to_quat(1.2, 0.0, 0.0), P.hover_thrust), P, 0.5)
    assert np.max(np.abs(states[:, OMEGA][:, 0])) <= P.max_rate_roll_pitch_rad_s + 1e-9


# --- drag and wind ------------------------------------------------------------------------------


def test_terminal_velocity_under_constant_tilt():
    p = VehicleParams(drag_per_s=(0.5, 0.8, 1.0))  # faster settling than the defaults
    tilt = 0.15
    q = euler_to_quat(0.0, -tilt, 0.0)
    thrust = p.hover_thrust / math.cos(tilt)  # vertical thrust component balances weight
    s0 = hover_state(p, (0.0, 0.0, -100.0))
    s0[QUAT], s0[THRUST] = q, thrust
    states, _ = rollout(s0, AttitudeCmd(q, thrust), p, 16.0)
    v_terminal = GRAVITY_MPS2 * math.tan(tilt) / p.drag_per_s[0]
    assert states[-1, VX] == pytest.approx(v_terminal, rel=1e-3)
    assert abs(states[-1, VZ]) < 1e-6


def test_level_hover_drifts_with_the_wind():
    p = VehicleParams(drag_per_s=(0.5, 0.5, 1.0))
    wind = np.array([2.0, -1.0, 0.0])
    s0 = hover_state(p, (0.0, 0.0, -100.0))
    states, _ = rollout(s0, AttitudeCmd(LEVEL, p.hover_thrust), p, 16.0, wind)
    np.testing.assert_allclose(states[-1, VEL], wind, atol=2e-3)


# --- disturbances -------------------------------------------------------------------------------


def test_wind_and_noise_are_exactly_zero_by_default():
    rng = np.random.default_rng(0)
    wind = WindModel(WindConfig(), rng)
    noise = SensorNoise(SensorNoiseConfig(), rng)
    p, v, q = np.array([1.0, -2.0, -3.0]), np.array([0.5, 0.0, -0.1]), euler_to_quat(0.1, 0.2, 0.3)
    for _ in range(100):
        w = wind.step(P.dt_s)
        assert np.all(w == 0.0)
        pn, vn, qn = noise.apply(p, v, q)
        np.testing.assert_array_equal(pn, p)
        np.testing.assert_array_equal(vn, v)
        np.testing.assert_array_equal(qn, q)


def test_calm_wind_draws_nothing_and_noise_draws_the_same_on_or_off():
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    calm = WindModel(WindConfig(mean_ned=(1.0, 0.0, 0.0)), rng)
    for _ in range(10):
        np.testing.assert_array_equal(calm.step(0.01), [1.0, 0.0, 0.0])
    assert rng.bit_generator.state == before  # the physics loop pays nothing for no wind
    on_rng, off_rng = np.random.default_rng(5), np.random.default_rng(5)
    on_n, off_n = (
        SensorNoise(SensorNoiseConfig(0.1, 0.05, 0.01), on_rng),
        SensorNoise(SensorNoiseConfig(), off_rng),
    )
    for _ in range(10):
        on_n.sample(), off_n.sample()
    assert on_rng.bit_generator.state == off_rng.bit_generator.state


def test_disturbances_reproducible_for_a_seed():
    cfg = WindConfig(mean_ned=(1.0, 0.0, 0.0), sigma_mps=(1.0, 1.0, 0.3), time_constant_s=1.0)
    ncfg = SensorNoiseConfig(pos_std_m=0.1, vel_std_mps=0.05, att_std_rad=0.01)

    def run(seed):
        rng = np.random.default_rng(seed)
        wind, noise = WindModel(cfg, rng), SensorNoise(ncfg, rng)
        q = euler_to_quat(0.1, 0.2, 0.3)
        out = []
        for _ in range(50):
            out.append(wind.step(0.01))
            out.extend(noise.apply(np.zeros(3), np.zeros(3), q))
        return np.concatenate(out)

    np.testing.assert_array_equal(run(42), run(42))
    assert not np.array_equal(run(42), run(43))


def test_gust_statistics():
    cfg = WindConfig(mean_ned=(2.0, 0.0, 0.0), sigma_mps=(1.0, 0.5, 0.0), time_constant_s=0.5)
    wind = WindModel(cfg, np.random.default_rng(3))
    w = np.array([wind.step(0.05) for _ in range(20000)])
    np.testing.assert_allclose(w.mean(axis=0), cfg.mean_ned, atol=0.1)
    np.testing.assert_allclose(w.std(axis=0), cfg.sigma_mps, rtol=0.1, atol=1e-12)
    lag = round(cfg.time_constant_s / 0.05)  # autocorrelation at one time constant ~ 1/e
    x = w[:, 0] - w[:, 0].mean()
    assert np.corrcoef(x[:-lag], x[lag:])[0, 1] == pytest.approx(math.exp(-1), abs=0.08)


def test_attitude_noise_is_small_rotation():
    noise = SensorNoise(SensorNoiseConfig(att_std_rad=0.01), np.random.default_rng(0))
    q = euler_to_quat(0.1, 0.2, 0.3)
    errs = []
    for _ in range(500):
        _, _, qn = noise.apply(np.zeros(3), np.zeros(3), q)
        assert np.linalg.norm(qn) == pytest.approx(1.0, abs=1e-12)
        errs.append(2 * math.acos(min(1.0, abs(float(np.dot(qn, q))))))
    # |rotation vector| of a 3-D isotropic Gaussian: mean sigma * sqrt(8/pi).
    assert np.mean(errs) == pytest.approx(0.01 * math.sqrt(8 / math.pi), rel=0.1)


def test_compiled_period_is_the_python_step():
    """vehicle_sim/period.py (lockstep) integrates the same flight steps as dynamics.step, to
    rounding, for changing commands and winds."""
    from vehicle_sim.period import PeriodIntegrator

    rng = np.random.default_rng(5)
    ig = PeriodIntegrator(P, 20)
    for _ in range(10):
        s = make_state(
            p_ned=(0.5, -0.3, -2.0), v_ned=rng.uniform(-2, 2, 3),
            q=(1.0, *rng.uniform(-0.2, 0.2, 3)), omega_body=rng.uniform(-1, 1, 3), thrust_norm=0.5,
        )  # fmt: skip
        cmds = [
            unpack_cmd(((1.0, *rng.uniform(-0.3, 0.3, 3)), rng.uniform(0.2, 0.9)))
            for _ in range(20)
        ]
        ig.x0[:] = s
        ig.cmds[:] = [(*q, thr) for q, thr in cmds]
        ig.winds[:] = rng.uniform(-3, 3, (20, 3))
        got = ig.run()
        for j in range(20):
            s, landed = step(s, cmds[j], P, P.dt_s, ig.winds[j])
            assert not landed
            np.testing.assert_allclose(got[j], s, rtol=0, atol=1e-12)
