"""The reference MPC solver: casadi.Opti + ipopt on the problem of `mpc_problem`, solved to
convergence and warm-started; slow, for checking the real-time solver against."""

from __future__ import annotations

import casadi
import numpy as np

from edge_controller.model import ND, NU, NX, ModelParams, euler_step_casadi
from edge_controller.mpc_problem import MpcSettings, SolveOut, weight_matrices


class OptiIpopt:
    """The reference: casadi.Opti + ipopt on the same problem, solved to convergence (with
    ``disturbance``: p = [d, u_s] as in `edge_controller.rti_hpipm`)."""

    def __init__(
        self, model: ModelParams, settings: MpcSettings, disturbance: bool = False
    ) -> None:
        n = settings.horizon
        qx, qu, qdu, qf = weight_matrices(settings)
        f_step = euler_step_casadi(model, settings.dt_pred_s, disturbance)
        opti = casadi.Opti()
        xs = opti.variable(NX, n + 1)
        us = opti.variable(NU, n)
        self.p_x0 = opti.parameter(NX)
        self.p_u_prev = opti.parameter(NU)
        self.p_x_ref = opti.parameter(NX, n)
        self.p_dist = opti.parameter(ND + NU) if disturbance else None
        u_d = casadi.DM(model.hover_input()) if not disturbance else self.p_dist[ND:]
        opti.subject_to(xs[:, 0] == self.p_x0)
        cost = 0
        for k in range(n):
            if disturbance:
                x_next = f_step(xs[:, k], us[:, k], self.p_dist[:ND])
            else:
                x_next = f_step(xs[:, k], us[:, k])
            opti.subject_to(xs[:, k + 1] == x_next)
            before = self.p_u_prev if k == 0 else us[:, k - 1]
            ex = self.p_x_ref[:, k] - xs[:, k + 1]
            eu = u_d - us[:, k]
            edu = us[:, k] - before
            cost += casadi.bilin(qx, ex, ex) + casadi.bilin(qu, eu, eu)
            cost += casadi.bilin(qdu, edu, edu)
        if qf is not None:
            ex = self.p_x_ref[:, n - 1] - xs[:, n]
            cost += casadi.bilin(casadi.DM(qf), ex, ex)
        opti.minimize(cost)
        tilt = settings.max_tilt_rad
        opti.subject_to(opti.bounded(settings.thrust_min_mps2, us[0, :], settings.thrust_max_mps2))
        opti.subject_to(opti.bounded(-tilt, us[1:, :], tilt))
        opti.solver(
            "ipopt",
            {"print_time": False, "error_on_fail": False},
            {"print_level": 0, "sb": "yes", "tol": 1e-10},
        )
        self.opti, self.xs, self.us = opti, xs, us

    def solve(self, x0, x_ref, u_prev, x_guess, u_guess, p=None) -> SolveOut:
        opti = self.opti
        if self.p_dist is not None:
            opti.set_value(self.p_dist, p)
        opti.set_value(self.p_x0, x0)
        opti.set_value(self.p_u_prev, u_prev)
        opti.set_value(self.p_x_ref, x_ref.T)
        guess_x = np.array(x_guess, dtype=float)
        guess_x[0] = x0
        opti.set_initial(self.xs, guess_x.T)
        opti.set_initial(self.us, u_guess.T)
        sol = opti.solve()
        stats = sol.stats()
        x_plan = np.atleast_2d(np.asarray(sol.value(self.xs))).reshape(NX, -1).T
        u_plan = np.atleast_2d(np.asarray(sol.value(self.us))).reshape(NU, -1).T
        return SolveOut(
            x_plan,
            u_plan,
            str(stats.get("return_status", "")),
            bool(stats.get("success", False)),
            int(stats.get("iter_count", 0)),
        )
