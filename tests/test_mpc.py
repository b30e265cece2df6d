"""NMPC: LQR known answer, QP check against a dense solver, closed loop, fallback, validation."""

from __future__ import annotations

import dataclasses

import casadi
import numpy as np
import pytest
import scipy.linalg

import edge_controller.mpc as mpc_mod
from bench.mpc import Rk4Plant, run_closed_loop
from edge_controller.missions import Mission, load_mission
from edge_controller.model import NU, NX, ModelParams, linearise_hover
from edge_controller.mpc import Mpc
from edge_controller.mpc_problem import MpcSettings, SolveOut, weight_matrices
from edge_controller.rti_hpipm import RtiHpipm

MODEL = ModelParams()
U_HOVER = MODEL.hover_input()
# The mission's circle about (0, 0, 1); at T0 it is up to speed at (1.5, 0, 1), heading +y.
CIRCLE = Mission(load_mission("circle"), np.array([0.0, -1.5, 0.0]))
T0 = CIRCLE.t_traj_start_s + 6.0
# Bounds far away, so "unconstrained" holds for the small-offset tests.
WIDE = dict(thrust_min_mps2=0.0, thrust_max_mps2=40.0, max_tilt_rad=1.5)


def _circle_ref(n: int, dt: float, t0: float = 0.0) -> np.ndarray:
    return CIRCLE.state_reference(T0 + t0 + dt * np.arange(1, n + 1))


def _circle_state(t: float) -> np.ndarray:
    return CIRCLE.state_reference(np.array([T0 + t]))[0]


# ------------------------------------------------------------------------------ known answer
def _lqr_settings(solver: str, **kw) -> tuple[MpcSettings, np.ndarray]:
    """Settings whose MPC is the infinite-horizon LQR of the Euler-discretised hover model.

    The MPC cost sums u_0..u_{N-1} and x_1..x_N; the LQR cost sums x_0..x_{N-1} (x_0 is fixed,
    so it only adds a constant) and u_0..u_{N-1}, plus x_N' P x_N. The MPC already weights x_N
    with Qx, so the terminal weight that makes the two identical is Qf = P - Qx (PSD).
    """
    # 20 x 0.02 s = 0.4 s: short enough that the terminal weight visibly shapes u_0.
    base = MpcSettings(horizon=20, dt_pred_s=0.02, q_du=(0.0, 0.0, 0.0), **WIDE)
    qx, qu, _, _ = weight_matrices(base)
    a, b = linearise_hover(MODEL)
    ad, bd = np.eye(NX) + base.dt_pred_s * a, base.dt_pred_s * b
    p = scipy.linalg.solve_discrete_are(ad, bd, qx, qu)
    k = np.linalg.solve(qu + bd.T @ p @ bd, bd.T @ p @ ad)
    return dataclasses.replace(base, q_f=p - qx, solver=solver, **kw), k


@pytest.mark.parametrize(
    ("solver", "iters"), [("opti_ipopt", 1), ("rti_hpipm", 1), ("rti_hpipm", 4)]
)
def test_first_input_equals_lqr_feedback(solver: str, iters: int) -> None:
    """For a small offset the first input deviation is -K x0.

    The model is nonlinear, so the MPC (solved exactly) differs from the LQR of its linearisation
    by O(|x0|^2): with |x0| ~ 1e-4 the measured relative difference is 1.8e-4 (and 1.8e-3 at
    |x0| ~ 1e-3: it scales with |x0| as it should). The 0.2 % allowed here is well below what an
    indexing slip does: Qf = P instead of P - Qx gives 2.8 %, no terminal weight 40 %.
    One RTI iteration from the hover guess solves the QP of the hover linearisation, which is
    the LQR problem up to the same O(|x0|^2).
    """
    settings, k = _lqr_settings(solver, sqp_iterations=iters)
    ctrl = Mpc(MODEL, settings)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x0 = 1e-4 * rng.normal(size=NX)
        ctrl.reset()
        res = ctrl.step(x0, np.zeros((settings.horizon, NX)), U_HOVER)
        assert res.source == "solve"
        du, du_lqr = res.u - U_HOVER, -k @ x0
        np.testing.assert_allclose(du, du_lqr, rtol=0, atol=2e-3 * np.linalg.norm(du_lqr))


def test_lqr_terminal_weight_matters() -> None:
    """Guard for the test above: Qf = P (the wrong indexing) gives a visibly different input."""
    good, k = _lqr_settings("opti_ipopt")
    wrong = dataclasses.replace(good, q_f=np.asarray(good.q_f) + np.diag(good.q_x))
    x0 = 1e-4 * np.random.default_rng(3).normal(size=NX)
    res = Mpc(MODEL, wrong).step(x0, np.zeros((good.horizon, NX)), U_HOVER)
    assert np.linalg.norm(res.u - U_HOVER + k @ x0) > 5 * 2e-3 * np.linalg.norm(k @ x0)


# ----------------------------------------------------------------------------- QP vs dense
def test_hpipm_qp_matches_dense_solver() -> None:
    """HPIPM can return a wrong answer with success=True on a badly structured QP: check the
    RTI's QP against qpOASES (dense) on data with active input bounds."""
    settings = MpcSettings(horizon=20)
    rti = RtiHpipm(MODEL, settings)
    n = settings.horizon
    x0 = np.array([0.5, -0.3, 0.2, 0.4, 0.1, -0.2, 0.05, -0.1])
    x_ref = _circle_ref(n, settings.dt_pred_s)
    x_ref[:, 0] += 3.0  # far away north: pitch command saturates
    w = rti.pack(np.tile(x0, (n + 1, 1)), np.tile(U_HOVER, (n, 1)), U_HOVER)
    h, g, a, b = rti.qp_data(w, x_ref.T)
    lbx, ubx = rti.bounds(w, x0, U_HOVER)
    sol = rti.qp(h=h, g=g, a=a, lba=b, uba=b, lbx=lbx, ubx=ubx)
    assert rti.qp.stats()["success"]
    dense = casadi.conic(
        "dense_ref",
        "qpoases",
        {"h": h.sparsity(), "a": a.sparsity()},
        {"printLevel": "none", "error_on_fail": True},
    )
    ref = dense(h=h, g=g, a=a, lba=b, uba=b, lbx=lbx, ubx=ubx)
    dw, dw_ref = np.array(sol["x"]).ravel(), np.array(ref["x"]).ravel()
    np.testing.assert_allclose(dw, dw_ref, atol=1e-5 * max(1.0, np.abs(dw_ref).max()))
    _, u_plan = rti.unpack(w + dw)
    assert np.isclose(u_plan[:, 2].max(), settings.max_tilt_rad)  # a bound really was active


def test_buffered_qp_matches_plain_call_over_a_sequence() -> None:
    """`solve` runs the QP through FunctionBuffers bound to numpy arrays, its outputs re-bound
    before each evaluation (the HPIPM plugin overwrites the buffer's output pointers: not
    re-bound, every answer after the first is the first one again). Over QPs that change, it
    must give what the plain call gives, to the last bit. (HPIPM for every QP here: the
    feedback law that answers unbounded ones first is tests/test_riccati.py's.)"""
    settings = MpcSettings(horizon=20)
    rti = RtiHpipm(MODEL, settings)
    rti.riccati = False
    n = settings.horizon
    rng = np.random.default_rng(5)
    answers = []
    for k in range(4):
        x0 = 0.1 * rng.normal(size=NX)
        x_ref = _circle_ref(n, settings.dt_pred_s, 0.7 * k)
        x_guess, u_guess = np.tile(x0, (n + 1, 1)), np.tile(U_HOVER, (n, 1))
        w = rti.pack(x_guess, u_guess, U_HOVER)
        h, g, a, b = rti.qp_data(w, x_ref.T)
        lbx, ubx = rti.bounds(w, x0, U_HOVER)
        plain = np.array(rti.qp(h=h, g=g, a=a, lba=b, uba=b, lbx=lbx, ubx=ubx)["x"]).ravel()
        out = rti.solve(x0, x_ref, U_HOVER, x_guess, u_guess)
        want_x, want_u = rti.unpack(w + plain)
        np.testing.assert_array_equal(out.u_plan, want_u)
        np.testing.assert_array_equal(out.x_plan, want_x)
        assert out.success and out.iterations > 0
        answers.append(out.u_plan[0])
    assert len({a.tobytes() for a in answers}) == len(answers)  # the QPs really differed


# ---------------------------------------------------------------------- RTI vs ipopt, loop
def test_rti_converges_to_ipopt_solution() -> None:
    n = 30
    x0 = np.array([1.2, 0.3, 0.8, 0.0, 0.5, 0.0, 0.02, -0.03])
    x_ref = _circle_ref(n, 0.05)
    u_prev = np.array([9.9, 0.01, -0.02])
    out = {}
    for solver, iters in (("opti_ipopt", 1), ("rti_hpipm", 8)):
        s = MpcSettings(horizon=n, solver=solver, sqp_iterations=iters)
        out[solver] = Mpc(MODEL, s).step(x0, x_ref, u_prev)
    np.testing.assert_allclose(out["rti_hpipm"].u_plan, out["opti_ipopt"].u_plan, atol=1e-4)
    # and a single RTI step from the cold (hover) guess is already close to it
    one = Mpc(MODEL, MpcSettings(horizon=n)).step(x0, x_ref, u_prev)
    assert np.all(np.abs(one.u - out["opti_ipopt"].u) < [0.3, 0.02, 0.02])


def test_closed_loop_tracks_circle() -> None:
    settings = MpcSettings(horizon=20, control_period_s=0.02)
    r = run_closed_loop(settings, MODEL, CIRCLE, 10.0, Rk4Plant())
    assert r.failures == 0 and r.fallbacks == 0
    assert np.sqrt(np.mean(r.errors_m**2)) < 0.02
    assert r.errors_m.max() < 0.05


def test_closed_loop_recovers_from_offset() -> None:
    """Start 0.5 m off the circle: must converge onto it, not merely stay on it."""
    settings = MpcSettings(horizon=20, control_period_s=0.02)
    ctrl = Mpc(MODEL, settings)
    plant = Rk4Plant()
    x = _circle_state(0.0) + np.r_[0.5, -0.3, 0.2, 0, 0, 0, 0, 0]
    plant.reset(x)
    u = U_HOVER
    for k in range(250):  # 5 s at 50 Hz
        t = 0.02 * k
        u = ctrl.step(plant.state(), _circle_ref(20, 0.05, t), u).u
        plant.advance(u, 0.02)
    err = np.linalg.norm(plant.state()[:3] - _circle_state(5.0)[:3])
    assert err < 0.02


def test_prepared_step_equals_unprepared_step() -> None:
    """The preparation phase changes when the linearisation is built, not the result: a flight
    whose every next step is prepared gives bit-identical inputs to one that prepares none,
    and a preparation made for another reference is not used (the fresh one is)."""
    settings = MpcSettings(horizon=20, control_period_s=0.02)
    plain, prepared = Mpc(MODEL, settings), Mpc(MODEL, settings)
    plant = Rk4Plant()
    plant.reset(_circle_state(0.0) + np.r_[0.2, -0.1, 0.1, 0, 0, 0, 0, 0])
    u = U_HOVER
    used = 0
    for k in range(100):
        t = 0.02 * k
        x_ref = _circle_ref(20, 0.05, t)
        a = plain.step(plant.state(), x_ref, u)
        b = prepared.step(plant.state(), x_ref, u)
        assert np.array_equal(a.u_plan, b.u_plan) and np.array_equal(a.x_plan, b.x_plan)
        u = a.u
        # Every third step is prepared for the wrong reference: it must not be used.
        t_next = t + (0.013 if k % 3 == 2 else 0.02)
        used += prepared.prepare(_circle_ref(20, 0.05, t_next), u) and k % 3 != 2
        plant.advance(u, 0.02)
    assert used > 60 and prepared.prepared_used == used - (k % 3 != 2)  # the last is unused
    assert plain.prepared_used == 0


# --------------------------------------------------------------------------------- fallback
def _solved_controller(**kw) -> tuple[Mpc, np.ndarray, np.ndarray]:
    settings = MpcSettings(horizon=20, **kw)
    ctrl = Mpc(MODEL, settings)
    x0 = _circle_state(0.0)
    x_ref = _circle_ref(20, settings.dt_pred_s)
    first = ctrl.step(x0, x_ref, U_HOVER)
    assert first.source == "solve"
    return ctrl, first.u_plan.copy(), x_ref


@pytest.mark.parametrize("mode", ["raise", "nan", "status"])
def test_failure_walks_the_old_plan_then_hovers(monkeypatch, mode: str) -> None:
    ctrl, plan, x_ref = _solved_controller()
    n = ctrl.horizon

    def broken(x0, x_ref, u_prev, x_guess, u_guess):
        if mode == "raise":
            raise RuntimeError("solver exploded")
        bad = np.full((n, NU), np.nan) if mode == "nan" else u_guess
        return SolveOut(x_guess, bad, "broken", mode != "status", 0)

    monkeypatch.setattr(ctrl._solver, "solve", broken)
    x0 = _circle_state(0.05)
    for i in range(1, n):
        res = ctrl.step(x0, x_ref, plan[i - 1])
        assert res.source == "fallback_plan" and not res.success
        np.testing.assert_array_equal(res.u, plan[i])
        np.testing.assert_array_equal(res.u_plan[0], plan[i])
        assert ctrl.failures == i
    for j in range(3):
        res = ctrl.step(x0, x_ref, res.u)
        assert res.source == "fallback_hover"
        np.testing.assert_array_equal(res.u, U_HOVER)
        assert np.all(np.isfinite(res.u_plan)) and np.all(np.isfinite(res.x_plan))
        assert ctrl.failures == n + j
    assert ctrl.misses == 0


def test_fallback_walks_plan_at_control_rate(monkeypatch) -> None:
    """With a 10 ms control period and 50 ms stages, each plan input is used five times."""
    ctrl, plan, x_ref = _solved_controller(control_period_s=0.01)
    monkeypatch.setattr(ctrl._solver, "solve", lambda *a: (_ for _ in ()).throw(RuntimeError))
    x0 = np.zeros(NX)
    got = [ctrl.step(x0, x_ref, U_HOVER).u for _ in range(9)]
    for age, u in enumerate(got, start=1):
        np.testing.assert_array_equal(u, plan[age // 5])


def test_deadline_miss_falls_back_and_counts(monkeypatch) -> None:
    ctrl, plan, x_ref = _solved_controller(deadline_s=0.5)
    clock = iter(np.arange(0.0, 100.0, 1.0))  # every solve now "takes" 1 s
    monkeypatch.setattr(mpc_mod.time, "perf_counter", lambda: next(clock))
    res = ctrl.step(np.zeros(NX), x_ref, U_HOVER)
    assert res.source == "fallback_plan" and "deadline" in res.status
    np.testing.assert_array_equal(res.u, plan[1])
    assert ctrl.misses == 1 and ctrl.failures == 0


def test_tiny_deadline_gives_hover_without_plan() -> None:
    ctrl = Mpc(MODEL, MpcSettings(horizon=20, deadline_s=1e-9))
    for i in range(1, 4):
        res = ctrl.step(np.zeros(NX), np.zeros((20, NX)), U_HOVER)
        assert res.source == "fallback_hover" and not res.success
        np.testing.assert_array_equal(res.u, U_HOVER)
        assert ctrl.misses == i
    ctrl.reset()
    assert ctrl.misses == 0 and ctrl.failures == 0


@pytest.mark.parametrize("which", ["x0", "x_ref", "u_prev"])
def test_non_finite_arguments_raise(which: str) -> None:
    ctrl = Mpc(MODEL, MpcSettings(horizon=20))
    args = {"x0": np.zeros(NX), "x_ref": np.zeros((20, NX)), "u_prev": U_HOVER.copy()}
    args[which] = args[which].copy()
    args[which].flat[1] = np.nan
    with pytest.raises(ValueError, match=which):
        ctrl.step(**args)
    assert ctrl.failures == 0


def test_wrong_shape_raises() -> None:
    ctrl = Mpc(MODEL, MpcSettings(horizon=20))
    with pytest.raises(ValueError, match="x_ref"):
        ctrl.step(np.zeros(NX), np.zeros((21, NX)), U_HOVER)


# ------------------------------------------------------------------------------- settings
@pytest.mark.parametrize("n", [19, 101, 0])
def test_horizon_out_of_range(n: int) -> None:
    with pytest.raises(ValueError, match="horizon"):
        MpcSettings(horizon=n)


@pytest.mark.parametrize(
    "kw",
    [
        {"q_x": (1.0,) * 7},
        {"q_u": (1.0, -1.0, 1.0)},
        {"solver": "acados"},
        {"dt_pred_s": 0.0},
        {"thrust_min_mps2": 20.0},
        {"deadline_s": -1.0},
        {"q_f": np.ones((3, 3))},
    ],
)
def test_other_settings_validated(kw: dict) -> None:
    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        MpcSettings(**kw)


def test_default_horizon_time() -> None:
    s = MpcSettings()
    assert s.horizon == 40 and s.horizon_s == pytest.approx(2.0)
