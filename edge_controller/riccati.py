"""The RTI's QP without its input boxes, solved by a Riccati recursion as an affine law in x0.

The QP of `edge_controller.rti_hpipm` has stage blocks: stage k holds (z_k, u_k), its cost a
14x14 block of the (constant) Gauss-Newton Hessian, and the dynamics couple stage k to k+1 only
(dz_{k+1} = A_k dz_k + B_k du_k + c_k). x0 enters through dz_0 alone. So everything but x0 can
be solved before the state arrives: the backward recursion gives each stage's feedback, and a
forward pass gives the whole step dw as dw0 + S (x0 - w_x0). On arrival the step is one
matrix-vector product (`AffineStep.at`).

That is the QP's solution whenever it keeps inside the input boxes: the QP is convex, so the
minimiser without the boxes, if it satisfies them, is the minimiser with them. When it does not,
the caller solves the boxed QP (HPIPM). `tests/test_riccati.py` checks both against a dense
solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi
import numpy as np


@dataclass(frozen=True)
class StageLayout:
    """Where the stage blocks sit in the CasADi QP data (fixed by the sparsities).

    nz: the stage state size, nu: the input size, n: the stages; the decision vector is
    [z_0, u_0, ..., z_{N-1}, u_{N-1}, z_N].
    """

    n: int
    nz: int
    nu: int
    hess: np.ndarray  # (N, nz+nu, nz+nu) stage blocks of the constant Hessian
    hess_last: np.ndarray  # (nz, nz) the block of z_N

    @classmethod
    def from_qp(cls, n, nz, nu, h_sparsity, h_values, a_sparsity) -> StageLayout:
        """Blocks from the QP's Hessian (values: it is constant) and the Jacobian's pattern.
        Raises ValueError if the data are not stage-structured as this recursion needs."""
        ns = nz + nu
        nw = n * ns + nz
        rows, cols = (np.asarray(v) for v in h_sparsity.get_triplet())
        if len(rows) and not np.all(_stage(rows, ns, n) == _stage(cols, ns, n)):
            raise ValueError("the Hessian couples stages: not a stage-wise QP")
        dense = np.zeros((nw, nw))
        dense[rows, cols] = np.asarray(h_values, dtype=float).ravel()
        hess = np.stack([dense[k * ns : (k + 1) * ns, k * ns : (k + 1) * ns] for k in range(n)])
        hess_last = dense[n * ns :, n * ns :].copy()
        arows, acols = (np.asarray(v) for v in a_sparsity.get_triplet())
        local = acols - (arows // nz) * ns
        own = (local >= 0) & (local < ns)  # A_k and B_k; the rest must be the -I on z_{k+1}
        nxt = local - ns
        if not np.all(own | ((nxt >= 0) & (nxt < nz) & (nxt == arows % nz))):
            raise ValueError("the dynamics couple more than neighbouring stages")
        return cls(n, nz, nu, hess, hess_last)


def _stage(index: np.ndarray, ns: int, n: int) -> np.ndarray:
    return np.minimum(index // ns, n)


@dataclass
class AffineStep:
    """The QP's step without the input boxes, as a function of x0: dw = dw0 + S (x0 - w_x0)."""

    dw0: np.ndarray  # (nw,)
    sens_t: np.ndarray  # (nx, nw): S transposed
    w_x0: np.ndarray  # (nx,) the x part of z_0 in the point the QP was built at

    def at(self, x0: np.ndarray) -> np.ndarray:
        return self.dw0 + (x0 - self.w_x0) @ self.sens_t


def riccati_function(layout: StageLayout, a_sparsity, nx: int) -> casadi.Function:
    """The recursion as one CasADi Function, unrolled over the stages: (a, g, b, tail) -> the
    (nw, 1 + nx) matrix [dw0 S]. Backward, V_{k+1}(dz) = 0.5 dz' P dz + p' dz gives each
    stage's du_k = K_k dz_k + kff_k; forward, dz_0 = [x0 - w_x0, tail] carried as an affine
    function of x0. The constant Hessian's blocks and the dynamics' pattern are built in, so
    only structural nonzeros are computed (numpy, stage by stage, spends tens of microseconds
    a stage on call overhead alone).

    a, b: the Jacobian's nonzeros and the right-hand side (jac dw = b); g: the gradient;
    tail: dz_0's fixed entries after the x part (nz - nx of them)."""
    n, nz, nu = layout.n, layout.nz, layout.nu
    ns = nz + nu
    nw = n * ns + nz
    a = casadi.SX.sym("a", a_sparsity.nnz())
    g = casadi.SX.sym("g", nw)
    b = casadi.SX.sym("b", n * nz)
    tail = casadi.SX.sym("tail", nz - nx)
    rows, cols = (np.asarray(v) for v in a_sparsity.get_triplet())
    ms = []
    for k in range(n):
        sel = np.flatnonzero((rows // nz == k) & (cols >= k * ns) & (cols < (k + 1) * ns))
        m = casadi.SX(nz, ns)
        for i in sel:
            m[int(rows[i]) % nz, int(cols[i]) - k * ns] = a[int(i)]
        ms.append(m)
    c = [-b[k * nz : (k + 1) * nz] for k in range(n)]
    p_mat = casadi.SX(casadi.DM(layout.hess_last))
    p_vec = g[n * ns :]
    gains = [None] * n
    for k in range(n - 1, -1, -1):
        m = ms[k]
        big = casadi.SX(casadi.DM(layout.hess[k])) + casadi.mtimes([m.T, p_mat, m])
        vec = g[k * ns : (k + 1) * ns] + casadi.mtimes(m.T, casadi.mtimes(p_mat, c[k]) + p_vec)
        s_ur = big[nz:, :nz]
        gain = -casadi.solve(big[nz:, nz:], casadi.horzcat(s_ur, vec[nz:]))
        gains[k] = gain
        p_mat = big[:nz, :nz] + casadi.mtimes(s_ur.T, gain[:, :nz])
        p_mat = 0.5 * (p_mat + p_mat.T)
        p_vec = vec[:nz] + casadi.mtimes(s_ur.T, gain[:, nz])
    z = casadi.vertcat(
        casadi.horzcat(casadi.SX(nx, 1), casadi.SX.eye(nx)),
        casadi.horzcat(tail, casadi.SX(nz - nx, nx)),
    )
    blocks = []
    for k in range(n):
        gain = gains[k]
        du = casadi.mtimes(gain[:, :nz], z) + casadi.horzcat(gain[:, nz], casadi.SX(nu, nx))
        blocks += [z, du]
        z = casadi.mtimes(ms[k], casadi.vertcat(z, du)) + casadi.horzcat(c[k], casadi.SX(nz, nx))
    blocks.append(z)
    out = casadi.densify(casadi.vertcat(*blocks))
    return casadi.Function("rti_riccati", [a, g, b, tail], [out], ["a", "g", "b", "tail"], ["dw"])
