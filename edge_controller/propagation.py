"""The estimator's prediction, compiled: n RK4 steps of the model with one input held, and
optionally the EKF's transition Jacobian and process noise over those steps.

Per step of length h (A = df/dx at the step's start, CasADi's exact derivative of
`model.f_casadi`, the MPC's own model):
    F   = I + A h + (A h)^2 / 2        second order, so a tilt error reaches the position
    Phi = F Phi,  Qd = F Qd F' + Q(h)  white acceleration per axis, white roll/pitch rate
    x   = RK4(x, u, h)
With the disturbance model (edge_controller/disturbance.py) the state is augmented with
d = [s, f_x, f_y] (11 states), constant in the prediction and a random walk in Q.
Runs of 16, 8, 4, 2 and 1 steps are one step's SX function folded (a loop), any n a sum of
them, compiled (edge_controller/compiled.py), each evaluated through a CasADi FunctionBuffer
bound to this object's arrays: a plain call converts every argument, which costs more than
the steps themselves (`python -m bench.micro`, row propagate, times both).
"""

from __future__ import annotations

import casadi
import numpy as np

from edge_controller.compiled import compiled
from edge_controller.model import ND, NU, NX, ModelParams, f_casadi


def _q_step(
    h: casadi.SX, accel_psd: float, att_psd: float, dist_psd: tuple[float, ...] = ()
) -> casadi.SX:
    n = NX + len(dist_psd)
    q = casadi.SX.zeros(n, n)
    for i in range(3):
        q[i, i] = accel_psd * h**3 / 3.0
        q[i, i + 3] = q[i + 3, i] = accel_psd * h**2 / 2.0
        q[i + 3, i + 3] = accel_psd * h
    q[6, 6] = q[7, 7] = att_psd * h
    for i, psd in enumerate(dist_psd):
        q[NX + i, NX + i] = psd * h
    return q


BLOCKS = (16, 8, 4, 2, 1)  # steps per compiled function: any n is a sum of these
_BUILT: dict[tuple, list[casadi.Function]] = {}  # the block functions of each model and noise


class Propagator:
    """Fill `x`, `u`, `h` (and `phi`, `qd` for `with_cov`), call `advance(n, with_cov)`: they
    then hold the state n steps of h on (and the transition and noise accumulated over them).
    Matrices are (nx, nx) arrays in Fortran order; nx = 8, or 11 with `dist_psd` (the random
    walk PSDs of the disturbance states)."""

    def __init__(
        self,
        model: ModelParams,
        accel_psd: float,
        att_psd: float,
        dist_psd: tuple[float, ...] | None = None,
    ) -> None:
        self.nx = nx = NX if dist_psd is None else NX + ND
        if dist_psd is None:
            f = f_casadi(model)
        else:
            f_d = f_casadi(model, disturbance=True)
            xa, ua = casadi.SX.sym("x", nx), casadi.SX.sym("u", NU)
            xdot = casadi.vertcat(f_d(xa[:NX], ua, xa[NX:]), casadi.SX.zeros(ND))
            f = casadi.Function("f_aug", [xa, ua], [xdot])
        xs, us, hs = casadi.SX.sym("x", nx), casadi.SX.sym("u", NU), casadi.SX.sym("h")
        k1 = f(xs, us)
        k2 = f(xs + 0.5 * hs * k1, us)
        k3 = f(xs + 0.5 * hs * k2, us)
        k4 = f(xs + hs * k3, us)
        self._rk4 = casadi.Function(
            "rk4", [xs, us, hs], [xs + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)]
        )
        ah = casadi.jacobian(f(xs, us), xs) * hs
        self._trans = casadi.Function(
            "transition", [xs, us, hs], [casadi.DM.eye(nx) + ah + 0.5 * ah @ ah]
        )
        self._psd = (accel_psd, att_psd) + (() if dist_psd is None else tuple(dist_psd))
        self.x, self.u, self.h = np.zeros(nx), np.zeros(NU), np.zeros(1)
        self.phi = np.zeros((nx, nx), order="F")
        self.qd = np.zeros((nx, nx), order="F")
        self._x_out = np.zeros(nx)
        self._phi_out = np.zeros((nx, nx), order="F")
        self._qd_out = np.zeros((nx, nx), order="F")
        # All built now: building one (many control periods long) in flight would stall the loop.
        keys = [(n, cov) for n in BLOCKS for cov in (False, True)]
        shared = (repr(model), self._psd, nx)  # a fleet's estimators share their functions
        if shared not in _BUILT:
            _BUILT[shared] = [self._bind_function(n, cov) for n, cov in keys]
        fns = compiled(*_BUILT[shared])
        self._built = {key: self._bind(fn, *key) for key, fn in zip(keys, fns, strict=True)}

    def _step_function(self, with_cov: bool) -> casadi.Function:
        """One step, the state (with the covariance's Phi and Qd, column by column) in one
        vector: (v, u, h) -> v."""
        nx = self.nx
        v, u, h = (
            casadi.SX.sym("v", nx + (2 * nx * nx if with_cov else 0)),
            casadi.SX.sym("u", NU),
            casadi.SX.sym("h"),
        )
        x = v[:nx]
        if not with_cov:
            return casadi.Function("step", [v, u, h], [self._rk4(x, u, h)])
        phi = casadi.reshape(v[nx : nx + nx * nx], nx, nx)
        qd = casadi.reshape(v[nx + nx * nx :], nx, nx)
        q = _q_step(h, self._psd[0], self._psd[1], self._psd[2:])
        tr = self._trans(x, u, h)
        phi = tr @ phi
        qd = tr @ qd @ tr.T + q
        out = casadi.vertcat(self._rk4(x, u, h), casadi.vec(phi), casadi.vec(qd))
        return casadi.Function("step_cov", [v, u, h], [casadi.densify(out)])

    def _bind_function(self, n: int, with_cov: bool) -> casadi.Function:
        """The run of n steps, (x, u, h[, phi, qd]) -> (x[, phi, qd]): one step's function
        folded n times (a loop over a small body, whose code stays in the CPU's caches)."""
        nx = self.nx
        x0, u, h = casadi.MX.sym("x", nx), casadi.MX.sym("u", NU), casadi.MX.sym("h")
        phi0, qd0 = casadi.MX.sym("phi", nx, nx), casadi.MX.sym("qd", nx, nx)
        v0 = casadi.vertcat(x0, casadi.vec(phi0), casadi.vec(qd0)) if with_cov else x0
        run = self._step_function(with_cov).fold(n)
        v = run(v0, casadi.repmat(u, 1, n), casadi.repmat(h, 1, n))
        if with_cov:
            phi = casadi.reshape(v[nx : nx + nx * nx], nx, nx)
            qd = casadi.reshape(v[nx + nx * nx :], nx, nx)
            return casadi.Function(f"stretch_cov_{n}", [x0, u, h, phi0, qd0], [v[:nx], phi, qd])
        return casadi.Function(f"stretch_{n}", [x0, u, h], [v])

    def _bind(self, fn: casadi.Function, n: int, with_cov: bool) -> tuple:
        if with_cov:
            args = (self.x, self.u, self.h, self.phi, self.qd)
            results = (self._x_out, self._phi_out, self._qd_out)
        else:
            args, results = (self.x, self.u, self.h), (self._x_out,)
        buf, evaluate = fn.buffer()
        for i, arr in enumerate(args):
            buf.set_arg(i, memoryview(arr.reshape(-1, order="A")))
        for i, arr in enumerate(results):
            buf.set_res(i, memoryview(arr.reshape(-1, order="A")))
        return buf, evaluate

    def advance(self, n: int, with_cov: bool) -> None:
        for size in BLOCKS:
            while n >= size:
                buf, evaluate = self._built[(size, with_cov)]
                evaluate()
                if buf.ret() != 0:
                    raise RuntimeError(f"estimator propagation failed (code {buf.ret()})")
                self.x[:] = self._x_out
                if with_cov:
                    self.phi[:] = self._phi_out
                    self.qd[:] = self._qd_out
                n -= size
