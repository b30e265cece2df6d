"""Tests of the delay-compensating estimator (edge_controller/estimator.py).

The truth is the paper's model integrated with ``rk4_step_numpy`` at 400 Hz under a known,
piecewise-constant 50 Hz input sequence (an open-loop circle at ~1.5 m/s); measurements of it
are stamped when taken and delivered later, with seeded noise, the way telemetry reaches the
edge. Everything runs in simulated time, so the figures do not depend on machine load.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from configs.loader import ConfigError, from_dict
from edge_controller.estimator import DelayedStateEstimator, EstimatorConfig
from edge_controller.model import ModelParams, f_numpy, rk4_step_numpy
from edge_controller.propagation import Propagator
from geometry import rotation
from mavlink_bridge import frames
from vehicle_sim import dynamics
from vehicle_sim.params import VehicleParams

P = ModelParams()
TRUTH_DT = 0.0025  # 400 Hz
CMD_DT = 0.02  # 50 Hz commands and measurements
NOISE_STD = np.array([0.02] * 3 + [0.05] * 3 + [0.01] * 2)


def circle_input(t: float, r: float = 1.5, w: float = 1.0) -> np.ndarray:
    """Feed-forward input of a circle of radius r at w rad/s (r w = 1.5 m/s), tilt led by tau."""
    t = t + P.tau_roll_s
    v = np.array([-r * w * np.sin(w * t), r * w * np.cos(w * t), 0.0])
    a = np.array([-r * w * w * np.cos(w * t), -r * w * w * np.sin(w * t), 0.0])
    a += np.array([P.drag_x, P.drag_y, P.drag_z]) * v
    az = a[2] + P.g
    thrust = float(np.linalg.norm([a[0], a[1], az]))
    return np.array([thrust, np.arcsin(-a[1] / thrust), np.arctan2(a[0], az)])


class Scenario:
    """Truth at 400 Hz under inputs that change every 20 ms (command k applies at k * 20 ms).

    ``plant="model"``: the paper's model itself (rk4_step_numpy). ``plant="vehicle"``: the truth
    simulator (quaternion attitude cascade, rate loop, thrust lag), the commands sent through
    the same frame and thrust conversions as the wire, so the estimator's model is only close.
    """

    def __init__(self, duration_s: float, plant: str = "model") -> None:
        self.t_cmd = np.arange(0.0, duration_s + 0.5, CMD_DT)
        self.u = [circle_input(t) for t in self.t_cmd]
        n = int(round((duration_s + 0.4) / TRUTH_DT))
        per_cmd = int(round(CMD_DT / TRUTH_DT))
        if plant == "model":
            x = np.array([1.5, 0.0, 1.0, 0.0, 1.5, 0.0, 0.0, 0.0])
            states = [x]
            for i in range(n):
                x = rk4_step_numpy(x, self.u[i // per_cmd], P, TRUTH_DT)
                states.append(x)
        else:
            vp = VehicleParams(physics_rate_hz=1.0 / TRUTH_DT)
            assert vp.dt_s == TRUTH_DT
            s = dynamics.make_state(
                p_ned=(1.5, 0.0, -1.0), v_ned=(0.0, -1.5, 0.0), thrust_norm=vp.hover_thrust
            )

            def model_state(s: np.ndarray) -> np.ndarray:
                roll, pitch, _ = rotation.quat_to_euler(s[dynamics.QUAT])
                return frames.ned_state_to_model(s[dynamics.POS], s[dynamics.VEL], roll, pitch)

            states = [model_state(s)]
            for i in range(n):
                q, thr = frames.model_input_to_attitude_target(
                    self.u[i // per_cmd], vp.hover_thrust
                )
                s, _ = dynamics.step(s, dynamics.AttitudeCmd(q, thr), vp, TRUTH_DT)
                states.append(model_state(s))
        self.x = np.array(states)

    def truth(self, t: float) -> np.ndarray:
        i = int(round(t / TRUTH_DT))
        assert abs(i * TRUTH_DT - t) < 1e-9, "truth is sampled on the 400 Hz grid only"
        return self.x[i]


def run_delayed(
    sc: Scenario,
    cfg: EstimatorConfig,
    duration_s: float,
    noise: bool,
    seed: int = 7,
    delay_s: float = 0.05,
    jitter_s: float = 0.0,
    ahead_s: float = 0.03,
) -> dict:
    """Each 20 ms tick at t_now: deliver the measurements that have arrived (stamped t, arriving
    at t + delay +- jitter), predict the state at t_now + ahead (when the command computed now
    applies), compare with the truth there, and buffer that command. Returns error figures."""
    rng = np.random.default_rng(seed)
    est = DelayedStateEstimator(P, cfg)
    t_meas = np.arange(0.0, duration_s, CMD_DT)
    z = [sc.truth(t) + (rng.standard_normal(8) * NOISE_STD if noise else 0.0) for t in t_meas]
    arrive = t_meas + delay_s + rng.uniform(-jitter_s, jitter_s, len(t_meas))
    order = np.argsort(arrive, kind="stable")
    delivered = 0
    newest_raw = None
    err_est, err_raw = [], []
    sent = 0
    for t_now in np.arange(0.1, duration_s, CMD_DT):
        # the commands already sent: every one applying up to now + ahead
        while sent < len(sc.t_cmd) and sc.t_cmd[sent] <= t_now + ahead_s + 1e-9:
            est.add_command(sc.t_cmd[sent], sc.u[sent])
            sent += 1
        while delivered < len(order) and arrive[order[delivered]] <= t_now + 1e-9:
            j = order[delivered]
            est.add_measurement(t_meas[j], z[j])
            if newest_raw is None or t_meas[j] > newest_raw[0]:
                newest_raw = (t_meas[j], z[j])
            delivered += 1
        x_pred = est.predict(t_now + ahead_s)
        if t_now >= 1.0:  # after the filter has converged
            x_true = sc.truth(round((t_now + ahead_s) / TRUTH_DT) * TRUTH_DT)
            err_est.append(np.linalg.norm(x_pred[:3] - x_true[:3]))
            err_raw.append(np.linalg.norm(newest_raw[1][:3] - x_true[:3]))
    speed = np.linalg.norm(sc.x[:, 3:6], axis=1)
    return {
        "rms_est": float(np.sqrt(np.mean(np.square(err_est)))),
        "rms_raw": float(np.sqrt(np.mean(np.square(err_raw)))),
        "max_est": float(np.max(err_est)),
        "mean_speed": float(speed.mean()),
        "counters": est.counters.as_dict(),
        "delivered": delivered,
    }


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return Scenario(duration_s=8.0)


# ------------------------------------------------------------------- the model inside


def _random_point(rng):
    x = rng.uniform(-1, 1, 8) * [5, 5, 5, 3, 3, 3, 0.5, 0.5]
    u = rng.uniform([5, -0.4, -0.4], [15, 0.4, 0.4])
    return x, u


def test_compiled_prediction_is_the_reference_rk4():
    prop = Propagator(P, 0.5, 0.01)
    rng = np.random.default_rng(0)
    for n in (1, 3, 8):
        for _ in range(10):
            x, u = _random_point(rng)
            prop.x[:], prop.u[:], prop.h[0] = x, u, 0.005
            prop.advance(n, with_cov=False)
            want = x
            for _ in range(n):
                want = rk4_step_numpy(want, u, P, 0.005)
            np.testing.assert_allclose(prop.x, want, rtol=0, atol=1e-12)


def test_covariance_transition_is_the_linearised_prediction():
    """Phi over a stretch is the product of the documented per-step transitions and close to
    the Jacobian of the RK4 map; Qd is symmetric PSD, and one step's Qd from zero is Q(h)."""
    prop = Propagator(P, accel_psd=0.5, att_psd=0.01)
    rng = np.random.default_rng(1)
    h, n = 0.005, 10

    def flow(x, u):
        for _ in range(n):
            x = rk4_step_numpy(x, u, P, h)
        return x

    for _ in range(10):
        x, u = _random_point(rng)
        prop.x[:], prop.u[:], prop.h[0] = x, u, h
        prop.phi[:], prop.qd[:] = np.eye(8), 0.0
        prop.advance(n, with_cov=True)
        eps = 1e-6
        fd = np.column_stack(
            [(flow(x + eps * e, u) - flow(x - eps * e, u)) / (2 * eps) for e in np.eye(8)]
        )
        # The documented step (F = I + A h + (A h)^2 / 2, A = df/dx at the step's start) in
        # numpy, A by central differences of the reference model: the code does what it says.
        phi_ref, xs = np.eye(8), x
        for _ in range(n):
            a = np.column_stack(
                [(f_numpy(xs + eps * e, u, P) - f_numpy(xs - eps * e, u, P)) / (2 * eps)
                 for e in np.eye(8)]
            )  # fmt: skip
            phi_ref = (np.eye(8) + a * h + 0.5 * (a * h) @ (a * h)) @ phi_ref
            xs = rk4_step_numpy(xs, u, P, h)
        np.testing.assert_allclose(prop.phi, phi_ref, rtol=0, atol=1e-7)
        # ...and what it says is close to the true linearisation of the prediction.
        np.testing.assert_allclose(prop.phi, fd, rtol=0, atol=1e-2)
        np.testing.assert_allclose(prop.qd, prop.qd.T, rtol=0, atol=1e-15)
        assert np.linalg.eigvalsh(prop.qd).min() > -1e-15
    prop.phi[:], prop.qd[:] = np.eye(8), 0.0
    prop.advance(1, with_cov=True)
    q = prop.qd
    assert q[0, 0] == pytest.approx(0.5 * h**3 / 3) and q[0, 3] == pytest.approx(0.5 * h**2 / 2)
    assert q[3, 3] == pytest.approx(0.5 * h) and q[6, 6] == pytest.approx(0.01 * h)


def test_predicts_through_the_delay_with_noise(scenario):
    res = run_delayed(scenario, EstimatorConfig(), 8.0, noise=True, jitter_s=0.015)
    assert 1.3 < res["mean_speed"] < 1.8, res
    assert res["rms_est"] < 0.02, res
    # 80 ms of flight at ~1.5 m/s is ~12 cm: the raw delayed state is far worse
    assert res["rms_raw"] > 3.0 * res["rms_est"], res
    assert res["rms_raw"] > 0.08, res
    # jitter of +-15 ms around 20 ms spacing reorders some measurements: all still fused
    c = res["counters"]
    assert c["out_of_order"] > 0 and c["fused"] == res["delivered"] > 390, c
    assert c["duplicates"] == c["too_old"] == c["non_finite"] == 0, c


def test_predicts_through_the_delay_on_the_truth_simulator():
    # The plant is not the model (attitude cascade, thrust lag): the default process noise has
    # to absorb the difference.
    res = run_delayed(Scenario(6.0, plant="vehicle"), EstimatorConfig(), 6.0, noise=True)
    assert 1.3 < res["mean_speed"] < 1.8, res
    assert res["rms_est"] < 0.02, res
    assert res["rms_raw"] > 3.0 * res["rms_est"], res


def test_noise_free_delayed_prediction_is_the_truth(scenario):
    # Same model, same inputs, RK4 on both sides: only integration error is left.
    res = run_delayed(scenario, EstimatorConfig(), 4.0, noise=False, delay_s=0.06, ahead_s=0.04)
    assert res["max_est"] < 1e-6, res
    assert res["rms_raw"] > 0.1, res


def test_noise_free_no_delay_predict_at_the_stamp_is_the_measurement(scenario):
    est = DelayedStateEstimator(P, EstimatorConfig())
    for k, t in enumerate(np.arange(0.0, 2.0, CMD_DT)):
        est.add_command(t, scenario.u[k])
        z = scenario.truth(t)
        assert est.add_measurement(t, z)
        np.testing.assert_allclose(est.predict(t), z, rtol=0, atol=1e-6)
        t_last, x_last, p_last = est.latest()
        assert t_last == t and np.all(np.linalg.eigvalsh(p_last) > 0)


def test_hover_before_the_first_command_and_piecewise_constant_inputs():
    est = DelayedStateEstimator(P, EstimatorConfig())
    x0 = np.zeros(8)
    x0[2] = 1.0
    est.add_measurement(0.0, x0)
    # no command: hover input holds the state exactly
    np.testing.assert_allclose(est.predict(0.3), x0, rtol=0, atol=1e-12)
    u = np.array([P.g, 0.1, 0.0])
    est.add_command(0.1, u)
    x = x0
    for _ in range(int(0.1 / 0.005)):
        x = rk4_step_numpy(x, u, P, 0.005)
    np.testing.assert_allclose(est.predict(0.2), x, rtol=0, atol=1e-12)


# ------------------------------------------------------------------- out of order, duplicates


def _measurements(n: int, seed: int = 3) -> tuple[np.ndarray, list[np.ndarray], Scenario]:
    sc = Scenario(duration_s=n * CMD_DT)
    rng = np.random.default_rng(seed)
    t = np.arange(n) * CMD_DT
    return t, [sc.truth(ti) + rng.standard_normal(8) * NOISE_STD for ti in t], sc


MEAS_T, MEAS_Z, MEAS_SC = _measurements(60)


def _fused(order) -> DelayedStateEstimator:
    est = DelayedStateEstimator(P, EstimatorConfig())
    for tc, u in zip(MEAS_SC.t_cmd, MEAS_SC.u, strict=True):
        est.add_command(tc, u)
    for j in order:
        assert est.add_measurement(MEAS_T[j], MEAS_Z[j])
    return est


IN_ORDER = _fused(range(len(MEAS_T)))


def test_prepared_fusion_is_the_unprepared_fusion_and_filterpys():
    """prepare() moves work, not results: interleaving commands, preparations (some for a
    stamp that does not come) and measurements gives the posteriors of plain fusion, bit for
    bit; and each fusion is filterpy's EKF predict + update on the propagated prior."""
    plain = DelayedStateEstimator(P, EstimatorConfig())
    ahead = DelayedStateEstimator(P, EstimatorConfig())
    reused = 0
    for k, (t, z) in enumerate(zip(MEAS_T, MEAS_Z, strict=True)):
        for est in (plain, ahead):
            est.add_command(MEAS_SC.t_cmd[k], MEAS_SC.u[k])
        if k:
            ahead.prepare(t if k % 4 else t + 0.005)  # every 4th guess is wrong
            memo = ahead._gain_memo
        for est in (plain, ahead):
            assert est.add_measurement(t, z)
        reused += bool(k) and k % 4 != 0 and ahead._gain_memo is memo
        _, x_a, p_a = plain.latest()
        _, x_b, p_b = ahead.latest()
        assert np.array_equal(x_a, x_b) and np.array_equal(p_a, p_b)
    assert reused >= 40
    # The last fusion redone with filterpy alone.
    from filterpy.kalman import ExtendedKalmanFilter

    j = len(plain._mt) - 1
    x_next, phi, qd = plain._propagate(plain._px[j - 1], plain._mt[j - 1], plain._mt[j], True)
    ekf = ExtendedKalmanFilter(dim_x=8, dim_z=8)
    ekf.x, ekf.R = x_next, plain._r.copy()  # the prior state: the model propagated
    ekf.P = phi @ plain._pp[j - 1] @ phi.T + qd  # filterpy's predict() on P
    ekf.update(plain._mz[j], lambda x: np.eye(8), lambda x: x)
    np.testing.assert_allclose(plain._px[j], ekf.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plain._pp[j], ekf.P, rtol=0, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.0, 0.0999), min_size=len(MEAS_T), max_size=len(MEAS_T)))
def test_shuffled_within_100ms_gives_the_in_order_posterior(lags):
    # arrival = stamp + a lag below 100 ms: any reordering a 100 ms jitter can cause
    order = np.argsort(MEAS_T + np.array(lags), kind="stable")
    est = _fused(order)
    t_a, x_a, p_a = IN_ORDER.latest()
    t_b, x_b, p_b = est.latest()
    assert t_a == t_b
    np.testing.assert_allclose(x_b, x_a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(p_b, p_a, rtol=0, atol=1e-9)
    assert est.counters.fused == len(MEAS_T)
    assert est.counters.out_of_order == sum(
        1 for i, j in enumerate(order) if j < max(order[: i + 1])
    )


def test_a_reversed_pair_is_reordered_and_counted():
    order = list(range(len(MEAS_T)))
    order[10], order[11] = order[11], order[10]
    est = _fused(order)
    assert est.counters.out_of_order == 1
    np.testing.assert_allclose(est.latest()[1], IN_ORDER.latest()[1], rtol=0, atol=1e-9)


def test_duplicates_are_refused_and_not_double_counted():
    est = _fused(range(len(MEAS_T)))
    before = est.latest()
    for j in (len(MEAS_T) - 1, 30, 0):  # resend the newest, an older one, the first
        assert not est.add_measurement(MEAS_T[j], MEAS_Z[j])
        assert not est.add_measurement(MEAS_T[j], MEAS_Z[j] + 0.5)  # same stamp, other values
    assert est.counters.duplicates == 6
    assert est.counters.fused == len(MEAS_T)
    after = est.latest()
    assert after[0] == before[0]
    np.testing.assert_array_equal(after[1], before[1])
    np.testing.assert_array_equal(after[2], before[2])


def test_measurement_older_than_history_is_refused():
    cfg = EstimatorConfig(history_s=0.5)
    est = DelayedStateEstimator(P, cfg)
    for t, z in zip(MEAS_T, MEAS_Z, strict=True):
        est.add_measurement(t, z)
    newest = MEAS_T[-1]
    before = est.latest()
    assert not est.add_measurement(newest - 0.5 - 0.01, MEAS_Z[0])
    assert est.counters.too_old == 1
    np.testing.assert_array_equal(est.latest()[1], before[1])
    # just inside the window: accepted, in its place
    assert est.add_measurement(newest - 0.49, MEAS_Z[-25])
    assert est.counters.out_of_order == 1 and est.latest()[0] == newest


def test_buffers_stay_bounded():
    cfg = EstimatorConfig(history_s=0.5)
    est = DelayedStateEstimator(P, cfg)
    for k in range(1000):
        est.add_command(k * CMD_DT + 0.05, np.array([P.g, 0.0, 0.0]))
        est.add_measurement(k * CMD_DT, np.zeros(8))
    assert len(est._mt) <= 0.5 / CMD_DT + 2
    assert len(est._ct) <= 0.5 / CMD_DT + 5
    # link loss: commands keep coming, no measurement; the command buffer stays bounded too
    for k in range(1000, 3000):
        est.add_command(k * CMD_DT, np.array([P.g, 0.0, 0.0]))
    assert len(est._ct) <= (2 * 0.5 + 0.5) / CMD_DT + 2


def test_late_command_refits_as_if_it_had_been_there():
    base = DelayedStateEstimator(P, EstimatorConfig())
    late = DelayedStateEstimator(P, EstimatorConfig())
    t_late, u_late = 0.41, np.array([P.g, 0.2, -0.1])  # a distinct input for 5 ms
    base.add_command(t_late, u_late)
    for tc, u in zip(MEAS_SC.t_cmd, MEAS_SC.u, strict=True):
        base.add_command(tc, u)
        late.add_command(tc, u)
    for t, z in zip(MEAS_T, MEAS_Z, strict=True):
        base.add_measurement(t, z)
        late.add_measurement(t, z)
    # the posterior right after it differs without it
    j = int(np.searchsorted(MEAS_T, t_late))
    assert np.abs(late._px[j] - base._px[j]).max() > 1e-4
    late.add_command(t_late, u_late)  # arrives after the measurements stamped later than it
    assert late.counters.late_commands == 1
    for j in range(len(MEAS_T)):
        np.testing.assert_allclose(late._px[j], base._px[j], rtol=0, atol=1e-12)
        np.testing.assert_allclose(late._pp[j], base._pp[j], rtol=0, atol=1e-12)


def test_gap_longer_than_history_reseeds_from_the_measurement():
    est = DelayedStateEstimator(P, EstimatorConfig(history_s=0.5))
    est.add_measurement(0.0, np.zeros(8))
    z = np.full(8, 0.1)
    assert est.add_measurement(3.0, z)
    np.testing.assert_array_equal(est.latest()[1], z)


def test_predict_horizon_is_capped():
    cfg = EstimatorConfig(max_predict_s=0.2)
    est = DelayedStateEstimator(P, cfg)
    z = np.zeros(8)
    z[3] = 1.0  # moving north at 1 m/s
    est.add_measurement(0.0, z)
    np.testing.assert_allclose(est.predict(100.0), est.predict(0.2), rtol=0, atol=0)
    # before the oldest posterior: that posterior
    np.testing.assert_array_equal(est.predict(-1.0), est.latest()[1])


# ------------------------------------------------------------------- disabled, non-finite


def test_disabled_returns_the_raw_newest_measurement():
    est = DelayedStateEstimator(P, EstimatorConfig(enabled=False))
    est.add_command(0.0, np.array([12.0, 0.3, -0.2]))
    est.add_measurement(0.10, MEAS_Z[5])
    est.add_measurement(0.04, MEAS_Z[2])  # older, arrives later: not the newest
    for t in (0.0, 0.1, 0.5):
        np.testing.assert_array_equal(est.predict(t), MEAS_Z[5])
    t, x, _ = est.latest()
    assert t == 0.10
    np.testing.assert_array_equal(x, MEAS_Z[5])
    assert est.counters.fused == 2 and est.counters.out_of_order == 1
    assert not est.add_measurement(0.10, MEAS_Z[7])  # duplicates still refused
    np.testing.assert_array_equal(est.predict(0.2), MEAS_Z[5])


def test_non_finite_inputs_are_refused():
    est = DelayedStateEstimator(P, EstimatorConfig())
    bad = np.zeros(8)
    bad[4] = math.nan
    assert not est.add_measurement(0.0, bad)
    assert not est.add_measurement(math.nan, np.zeros(8))
    assert not est.add_measurement(math.inf, np.zeros(8))
    assert not est.ready
    assert est.add_measurement(0.0, np.zeros(8))
    est.add_command(0.01, np.array([math.inf, 0.0, 0.0]))
    est.add_command(math.nan, np.array([P.g, 0.0, 0.0]))
    assert est.counters.non_finite == 5
    x = est.predict(0.2)
    np.testing.assert_array_equal(x, np.zeros(8))  # hover held, the bad command never used
    bad2 = np.zeros(8)
    bad2[7] = -math.inf
    assert not est.add_measurement(0.02, bad2)
    assert est.add_measurement(0.04, np.zeros(8))
    _, x, p = est.latest()
    assert np.isfinite(x).all() and np.isfinite(p).all()
    with pytest.raises(ValueError, match="t_s"):
        est.predict(math.nan)
    with pytest.raises(ValueError, match="shape"):
        est.add_measurement(0.1, np.zeros(7))


def test_needs_a_measurement_before_predicting():
    est = DelayedStateEstimator(P, EstimatorConfig())
    with pytest.raises(RuntimeError):
        est.predict(0.0)
    with pytest.raises(RuntimeError):
        est.latest()
    est.add_measurement(0.0, np.zeros(8))
    est.reset()
    assert not est.ready and est.counters.fused == 0


# ------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("pos_std_m", 0.0),
        ("vel_std_mps", -1.0),
        ("att_std_rad", math.nan),
        ("accel_psd", 0.0),
        ("att_psd", 1e9),
        ("history_s", 0.0),
        ("step_s", 1.0),
        ("max_predict_s", 0.0),
        ("kind", "ukf"),
        ("enabled", "yes"),
    ],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        EstimatorConfig(**{field: value})


def test_config_loads_through_the_settings_loader():
    cfg = from_dict(EstimatorConfig, {"accel_psd": 1.0, "history_s": 1.0}, where="test.toml")
    assert cfg.accel_psd == 1.0 and cfg.history_s == 1.0
    with pytest.raises(ConfigError, match="step_s"):
        from_dict(EstimatorConfig, {"step_s": 0.5}, where="test.toml")
