"""The RTI's feedback law: the QP without its input boxes solved ahead as an affine law in x0,
against a dense KKT solve and against HPIPM; HPIPM where a bound is active."""

from __future__ import annotations

import casadi
import numpy as np
import pytest

from edge_controller.missions import Mission, load_mission
from edge_controller.model import NX, ModelParams
from edge_controller.mpc import Mpc
from edge_controller.mpc_problem import MpcSettings
from edge_controller.riccati import StageLayout
from edge_controller.rti_hpipm import RtiHpipm

MODEL = ModelParams()
U_HOVER = MODEL.hover_input()
CIRCLE = Mission(load_mission("circle"), np.array([0.0, -1.5, 0.0]))
T0 = CIRCLE.t_traj_start_s + 6.0


def _problem(n: int, offset_m: float, seed: int = 1):
    """A circle point, the state `offset_m` off it, and a guess a few RTI steps old."""
    x_ref = CIRCLE.state_reference(T0 + 0.05 * np.arange(1, n + 1))
    rng = np.random.default_rng(seed)
    x0 = x_ref[0] + np.r_[offset_m * rng.normal(size=3), 0.05 * rng.normal(size=5)]
    return x_ref, x0, np.tile(x0, (n + 1, 1)), np.tile(U_HOVER, (n, 1))


def _dense_kkt(rti: RtiHpipm, w, x0, x_ref):
    """The QP's equality-constrained minimiser (boxes ignored, z_0 fixed), by one dense
    KKT solve: the reference the recursion must equal."""
    h, g, a, b = (np.array(casadi.DM(v).full()) for v in rti.qp_data(w, x_ref.T))
    g, b = g.ravel(), b.ravel()
    nw, m = h.shape[0], a.shape[0]
    fix = np.zeros((11, nw))
    fix[np.arange(11), np.arange(11)] = 1.0
    fixed = np.r_[x0 - w[:NX], U_HOVER - w[NX:11]]
    con = np.vstack([a, fix])
    kkt = np.block([[h, con.T], [con, np.zeros((m + 11, m + 11))]])
    return np.linalg.solve(kkt, np.r_[-g, b, fixed])[:nw]


@pytest.mark.parametrize("n", [20, 40])
def test_feedback_law_equals_the_dense_kkt_solution(n: int) -> None:
    rti = RtiHpipm(MODEL, MpcSettings(horizon=n))
    x_ref, x0, xg, ug = _problem(n, 0.05)
    w = rti.pack(xg, ug, U_HOVER)
    out = rti.solve(x0, x_ref, U_HOVER, xg, ug)
    assert out.status == "riccati" and out.iterations == 0 and rti.riccati_used == 1
    want_x, want_u = rti.unpack(w + _dense_kkt(rti, w, x0, x_ref))
    np.testing.assert_allclose(out.u_plan, want_u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.x_plan, want_x, rtol=0, atol=1e-9)


def test_feedback_law_is_the_qp_solution_hpipm_finds() -> None:
    """Same QP, HPIPM alone: the same plan to its tolerance."""
    n = 40
    fast, ref = RtiHpipm(MODEL, MpcSettings(horizon=n)), RtiHpipm(MODEL, MpcSettings(horizon=n))
    ref.riccati = False
    x_ref, x0, xg, ug = _problem(n, 0.05)
    a = fast.solve(x0, x_ref, U_HOVER, xg, ug)
    b = ref.solve(x0, x_ref, U_HOVER, xg, ug)
    assert a.status == "riccati" and b.status != "riccati" and b.iterations > 0
    np.testing.assert_allclose(a.u_plan, b.u_plan, rtol=0, atol=1e-6)


def test_one_preparation_serves_any_x0() -> None:
    """The law prepared before x0 is known gives, for each of several x0, what a fresh solve
    at that x0 gives, to the last bit (the same arrays, the same arithmetic)."""
    n = 30
    x_ref, x0, xg, ug = _problem(n, 0.05)
    prepared, fresh = (
        RtiHpipm(MODEL, MpcSettings(horizon=n)),
        RtiHpipm(MODEL, MpcSettings(horizon=n)),
    )
    for k, dx in enumerate(np.random.default_rng(2).normal(scale=0.03, size=(4, NX))):
        prepared.prepare(U_HOVER, x_ref, xg, ug)
        a = prepared.solve(x0 + dx, x_ref, U_HOVER, xg, ug)
        b = fresh.solve(x0 + dx, x_ref, U_HOVER, xg, ug)
        assert prepared.prepared_used == k + 1 and a.status == b.status == "riccati"
        np.testing.assert_array_equal(a.u_plan, b.u_plan)
        np.testing.assert_array_equal(a.x_plan, b.x_plan)


def test_an_active_bound_is_left_to_hpipm() -> None:
    """Far off the reference the unboxed law would tilt past the limit: that answer is not the
    QP's, so HPIPM solves it, and the plan keeps to the bound."""
    n = 20
    settings = MpcSettings(horizon=n)
    rti = RtiHpipm(MODEL, settings)
    x_ref, x0, xg, ug = _problem(n, 0.0)
    x_ref[:, 0] += 3.0
    out = rti.solve(x0, x_ref, U_HOVER, xg, ug)
    assert out.status != "riccati" and out.iterations > 0 and rti.riccati_used == 0
    assert np.isclose(np.abs(out.u_plan[:, 1:]).max(), settings.max_tilt_rad)
    assert np.abs(out.u_plan[:, 1:]).max() <= settings.max_tilt_rad + 1e-9


def test_closed_loop_with_the_law_flies_as_hpipm_alone() -> None:
    """A circle flown with the feedback law and with HPIPM for every QP: the same inputs to
    HPIPM's tolerance, step after step, and the law answered nearly every QP."""
    n = 20
    settings = MpcSettings(horizon=n, control_period_s=0.02)
    a, b = Mpc(MODEL, settings), Mpc(MODEL, settings)
    b._solver.riccati = False
    x = CIRCLE.state_reference(np.array([T0]))[0] + np.r_[0.1, -0.1, 0.05, 0, 0, 0, 0, 0]
    u = U_HOVER
    dt = 0.02
    from bench.mpc import Rk4Plant

    plant = Rk4Plant()
    plant.reset(x)
    worst = 0.0
    for k in range(150):
        x_ref = CIRCLE.state_reference(T0 + dt * k + 0.05 * np.arange(1, n + 1))
        ra, rb = a.step(plant.state(), x_ref, u), b.step(plant.state(), x_ref, u)
        worst = max(worst, float(np.abs(ra.u - rb.u).max()))
        u = ra.u
        plant.advance(u, dt)
    assert worst < 1e-5
    assert a._solver.riccati_used >= 140 and b._solver.riccati_used == 0


def test_a_hessian_coupling_stages_is_refused() -> None:
    n, nz, nu = 2, 2, 1
    nw = n * (nz + nu) + nz
    h = casadi.DM.eye(nw)
    h[0, nz + nu] = h[nz + nu, 0] = 0.5  # z_0 with z_1
    a = casadi.Sparsity.dense(n * nz, nw)
    with pytest.raises(ValueError, match="couples stages"):
        StageLayout.from_qp(n, nz, nu, h.sparsity(), h.nonzeros(), a)
