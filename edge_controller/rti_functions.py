"""The RTI's compiled functions, built once per problem and shared by every solver of it.

A fleet's edge flies K vehicles with one problem: one set of functions serves them all (each
solver binds its own buffers), so K vehicles cost one build and their steps run the same
instructions, which stay in the cache. The problem is the model, the weights, the bounds, the
horizon and the prediction step (`problem_key`); the deadline, the control period and the
iteration count are the solver's, not the functions'.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import casadi
import numpy as np

from edge_controller.model import ND, NU, NX, ModelParams, euler_step_casadi
from edge_controller.mpc_problem import MpcSettings, weight_matrices
from edge_controller.riccati import StageLayout, backward_function, forward_function

NZ = NX + NU  # augmented state of the RTI: [x, u_{k-1}]
HPIPM_INF = 1e4  # HPIPM boxes for "unbounded": 1e8 made HPIPM hit its iteration limit every QP


@dataclass(frozen=True)
class RtiFunctions:
    qp_data: casadi.Function  # (w, x_ref[, p]) -> the QP's h, g, a, b
    qp: casadi.Function  # HPIPM on that QP
    backward: casadi.Function  # (a, g, b) -> the feedback law's gains
    forward: casadi.Function  # (gains, a, b, dz0) -> the QP's step without the input boxes
    lbw: np.ndarray  # the decision vector's bounds (inputs only)
    ubw: np.ndarray


def problem_key(model: ModelParams, settings: MpcSettings, disturbance: bool) -> tuple:
    qf = None if settings.q_f is None else np.asarray(settings.q_f, dtype=float).tobytes()
    fields = (
        settings.horizon, settings.dt_pred_s, settings.q_x, settings.q_u, settings.q_du, qf,
        settings.thrust_min_mps2, settings.thrust_max_mps2, settings.max_tilt_rad,
        settings.qp_max_iter,
    )  # fmt: skip
    return (repr(model), fields, bool(disturbance))


_BUILT: dict[tuple, RtiFunctions] = {}
_BUILDING = threading.Lock()  # a fleet's vehicles may be set up from several threads


def rti_functions(model: ModelParams, settings: MpcSettings, disturbance: bool) -> RtiFunctions:
    """The functions of this problem (built on first use)."""
    key = problem_key(model, settings, disturbance)
    with _BUILDING:
        if key not in _BUILT:
            _BUILT[key] = _build(model, settings, disturbance)
        return _BUILT[key]


def _build(model: ModelParams, settings: MpcSettings, disturbance: bool) -> RtiFunctions:
    n = settings.horizon
    nw = (n + 1) * NZ + n * NU
    qx, qu, qdu, qf = weight_matrices(settings)
    f_step = euler_step_casadi(model, settings.dt_pred_s, disturbance)
    z = casadi.SX.sym("z", NZ)
    u = casadi.SX.sym("u", NU)
    par = casadi.SX.sym("p", ND + NU)  # [d, u_s], only with the disturbance model
    if disturbance:
        x_next = f_step(z[:NX], u, par[:ND])
        f_aug = casadi.Function("F_aug", [z, u, par], [casadi.vertcat(x_next, u)])
    else:
        f_aug = casadi.Function("F_aug", [z, u], [casadi.vertcat(f_step(z[:NX], u), u)])

    w = casadi.SX.sym("w", nw)
    x_ref = casadi.SX.sym("x_ref", NX, n)  # column j-1 is the reference for x_j
    stage = casadi.reshape(casadi.vertcat(w, casadi.SX.zeros(NU)), NZ + NU, n + 1)
    zs = stage[:NZ, :]  # (11, N+1)
    us = stage[NZ:, :n]  # (3, N)
    if disturbance:
        pars = casadi.repmat(par, 1, n)
        gaps = casadi.vec(f_aug.map(n)(zs[:, :n], us, pars) - zs[:, 1:])
        u_d = par[ND:]
    else:
        gaps = casadi.vec(f_aug.map(n)(zs[:, :n], us) - zs[:, 1:])
        u_d = casadi.DM(model.hover_input())
    cost = 0
    for j in range(1, n + 1):
        ex = x_ref[:, j - 1] - zs[:NX, j]
        eu = u_d - us[:, j - 1]
        edu = us[:, j - 1] - zs[NX:, j - 1]
        cost += casadi.bilin(qx, ex, ex) + casadi.bilin(qu, eu, eu)
        cost += casadi.bilin(qdu, edu, edu)
    if qf is not None:
        ex = x_ref[:, n - 1] - zs[:NX, n]
        cost += casadi.bilin(casadi.DM(qf), ex, ex)
    hess, grad = casadi.hessian(cost, w)
    jac = casadi.jacobian(gaps, w)

    lbw = np.full((n + 1, NZ + NU), -np.inf)
    ubw = np.full((n + 1, NZ + NU), np.inf)
    lbw[:, NZ:] = [settings.thrust_min_mps2, -settings.max_tilt_rad, -settings.max_tilt_rad]
    ubw[:, NZ:] = [settings.thrust_max_mps2, settings.max_tilt_rad, settings.max_tilt_rad]

    # The QP in the step dw: 0.5 dw' H dw + grad' dw, jac dw = -gaps, and the boxes of
    # `bounds` (numpy: x0 and u_prev only fix the first stage). Dense g and b: the QP's
    # inputs are, and the buffers below hold every number.
    ins, names = (
        ([w, x_ref, par], ["w", "x_ref", "p"]) if disturbance else ([w, x_ref], ["w", "x_ref"])
    )
    qp_data = casadi.Function(
        "rti_qp_data",
        ins,
        [hess, casadi.densify(grad), jac, casadi.densify(-gaps)],
        names,
        ["h", "g", "a", "b"],
    )
    qp = casadi.conic(
        "rti_qp",
        "hpipm",
        {"h": hess.sparsity(), "a": jac.sparsity()},
        {
            "N": n,
            "nx": [NZ] * (n + 1),
            "nu": [NU] * n + [0],
            "ng": [0] * (n + 1),
            "inf": HPIPM_INF,
            # speed_abs: the same iterations and plans as "speed", in less time per QP.
            # mu0 = 1: the QP is in the step dw from a shifted plan, so its start is close
            # and HPIPM needs fewer interior-point iterations for the same dw (tests/test_mpc.py
            # checks dw against a dense solver). `python -m bench.mpc` times the QPs.
            "hpipm": {"mode": "speed_abs", "iter_max": settings.qp_max_iter, "mu0": 1.0},
            "error_on_fail": False,
        },
    )
    # The Hessian is constant (the cost is quadratic in w): its blocks are read once.
    fun = qp_data
    h_values = fun(*[casadi.DM.zeros(fun.sparsity_in(i)) for i in range(fun.n_in())])[0]
    layout = StageLayout.from_qp(
        n, NZ, NU, hess.sparsity(), casadi.DM(h_values).nonzeros(), jac.sparsity()
    )
    lbw, ubw = lbw.ravel()[:nw], ubw.ravel()[:nw]
    backward = backward_function(layout, jac.sparsity())
    forward = forward_function(layout, jac.sparsity())
    return RtiFunctions(qp_data, qp, backward, forward, lbw, ubw)
