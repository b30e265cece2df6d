"""The EKF's covariance steps for a full-state measurement: filterpy's
`ExtendedKalmanFilter.predict` / `update` equations (the Joseph form), compiled into one CasADi
function and evaluated through a buffer bound to this object's arrays.

Written out in numpy they were a dozen calls on 8 x 8 matrices, each paying numpy's overhead
(`python -m bench.micro`, row `ekf update`, times both). The function is built of MX matrix
operations, so its C is a few loops (about 15 kB); built of scalars (SX) it is some 400 kB of
straight-line code, which a fleet's loop, each vehicle's step in turn, runs from cold caches:
slower there than numpy. tests/test_kalman.py holds the results to filterpy's within rounding
(the gain is a linear solve here, an inverse there).

The measurement is the first nz states (H = [I 0]): the products with H are slices.
"""

from __future__ import annotations

import casadi
import numpy as np

from edge_controller.compiled import compiled

# (nx, nz) -> the update's function, shared by every estimator of that size (a fleet's K).
_BUILT: dict[tuple[int, int], casadi.Function] = {}


def update_function(nx: int, nz: int) -> casadi.Function:
    """(P0, Phi, Qd, R) -> (K, P posterior): K the gain of measuring the first nz states of
    the prior P = Phi P0 Phi' + Qd with noise R, the posterior by the Joseph form."""
    p0, phi, qd = (casadi.MX.sym(name, nx, nx) for name in ("p0", "phi", "qd"))
    r = casadi.MX.sym("r", nz, nz)
    p_prior = casadi.mtimes([phi, p0, phi.T]) + qd
    pht = p_prior[:, :nz]  # P H'
    s = pht[:nz, :] + r  # H P H' + R
    k = casadi.solve(s, pht.T, "qr").T  # P H' S^-1 (S is symmetric)
    i_kh = casadi.MX.eye(nx)
    i_kh[:, :nz] = i_kh[:, :nz] - k
    p_post = casadi.mtimes([i_kh, p_prior, i_kh.T]) + casadi.mtimes([k, r, k.T])
    return casadi.Function(f"ekf_update_{nx}_{nz}", [p0, phi, qd, r], [k, casadi.densify(p_post)])


class FullStateUpdate:
    """`(P0, Phi, Qd) -> (K, P posterior)` for a measurement of the first len(r) states with
    noise `r` (copies: the arrays are this object's)."""

    def __init__(self, nx: int, r: np.ndarray) -> None:
        nz = r.shape[0]
        key = (nx, nz)
        if key not in _BUILT:
            _BUILT[key] = update_function(nx, nz)
        (fn,) = compiled(_BUILT[key])
        self._args = [np.zeros((nx, nx), order="F") for _ in range(3)]
        self._args.append(np.asfortranarray(r, dtype=float).copy())
        self._res = [np.zeros((nx, nz), order="F"), np.zeros((nx, nx), order="F")]
        self._buf, self._evaluate = fn.buffer()
        for i, arr in enumerate(self._args):
            self._buf.set_arg(i, memoryview(arr.reshape(-1, order="A")))
        for i, arr in enumerate(self._res):
            self._buf.set_res(i, memoryview(arr.reshape(-1, order="A")))

    def __call__(
        self, p0: np.ndarray, phi: np.ndarray, qd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        a = self._args
        a[0][:] = p0
        a[1][:] = phi
        a[2][:] = qd
        self._evaluate()
        if self._buf.ret() != 0:
            raise RuntimeError(f"estimator update failed (code {self._buf.ret()})")
        return np.array(self._res[0], order="C"), np.array(self._res[1], order="C")
