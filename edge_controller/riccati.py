"""The RTI's QP without its input boxes, solved by a Riccati recursion as an affine law in x0.

The QP of `edge_controller.rti_hpipm` has stage blocks: stage k holds (z_k, u_k), its cost a
14x14 block of the (constant) Gauss-Newton Hessian, and the dynamics couple stage k to k+1 only
(dz_{k+1} = A_k dz_k + B_k du_k + c_k). x0 enters through dz_0 alone. So everything but x0 can
be solved before the state arrives: the backward recursion gives each stage's feedback
(`backward_function`). On arrival only the forward pass from x0 runs (`forward_function`), a few
thousand multiply-adds.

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


def _stage_dynamics(layout: StageLayout, a_sparsity, a: casadi.SX) -> list[casadi.SX]:
    """[A_k B_k] of each stage, (nz, nz+nu) with the Jacobian's nonzeros `a` in place."""
    nz, ns = layout.nz, layout.nz + layout.nu
    rows, cols = (np.asarray(v) for v in a_sparsity.get_triplet())
    ms = []
    for k in range(layout.n):
        m = casadi.SX(nz, ns)
        sel = np.flatnonzero((rows // nz == k) & (cols >= k * ns) & (cols < (k + 1) * ns))
        for i in sel:
            m[int(rows[i]) % nz, int(cols[i]) - k * ns] = a[int(i)]
        ms.append(m)
    return ms


def _stage_pattern(layout: StageLayout, a_sparsity) -> tuple[np.ndarray, np.ndarray]:
    """(index into a, flat position in [A_k B_k]) per stage: (N, m) arrays, the same m
    entries (in the same places) in every stage, as the dynamics' Jacobian has them."""
    nz, ns = layout.nz, layout.nz + layout.nu
    rows, cols = (np.asarray(v) for v in a_sparsity.get_triplet())
    idx, pos = [], []
    for k in range(layout.n):
        sel = np.flatnonzero((rows // nz == k) & (cols >= k * ns) & (cols < (k + 1) * ns))
        idx.append(sel)
        pos.append((cols[sel] - k * ns) * nz + rows[sel] % nz)  # column-major in (nz, ns)
    if any(len(p) != len(pos[0]) or not np.array_equal(p, pos[0]) for p in pos):
        raise ValueError("the stages' dynamics differ in pattern: no one stage function")
    return np.array(idx), pos[0]


def _backward_stage(layout: StageLayout, hess: np.ndarray, pos: np.ndarray) -> casadi.Function:
    """One step of the recursion: (V_{k+1} = [vec P; p], the stage's Jacobian entries, its
    gradient and right-hand side) -> (V_k, the stage's [K_k | kff_k] column by column)."""
    nz, nu = layout.nz, layout.nu
    ns = nz + nu
    v = casadi.SX.sym("v", nz * nz + nz)
    am = casadi.SX.sym("a", len(pos))
    g = casadi.SX.sym("g", ns)
    b = casadi.SX.sym("b", nz)
    m = casadi.SX(nz, ns)
    for i, at in enumerate(pos):
        m[int(at) % nz, int(at) // nz] = am[i]
    p_mat, p_vec = casadi.reshape(v[: nz * nz], nz, nz), v[nz * nz :]
    c = -b  # dz_{k+1} = A dz_k + B du_k + c_k
    big = casadi.SX(casadi.DM(hess)) + casadi.mtimes([m.T, p_mat, m])
    vec = g + casadi.mtimes(m.T, casadi.mtimes(p_mat, c) + p_vec)
    s_ur = big[nz:, :nz]  # [[Q, S'], [S, R]]
    gain = -casadi.solve(big[nz:, nz:], casadi.horzcat(s_ur, vec[nz:]))
    p_mat = big[:nz, :nz] + casadi.mtimes(s_ur.T, gain[:, :nz])
    p_mat = 0.5 * (p_mat + p_mat.T)
    p_vec = vec[:nz] + casadi.mtimes(s_ur.T, gain[:, nz])
    v_out = casadi.densify(casadi.vertcat(casadi.vec(p_mat), p_vec))
    gain_out = casadi.densify(casadi.vec(gain))
    return casadi.Function("rti_riccati_stage", [v, am, g, b], [v_out, gain_out])


def backward_function(layout: StageLayout, a_sparsity) -> casadi.Function:
    """The backward recursion as one CasADi Function: (a, g, b) -> each stage's [K_k | kff_k]
    (3 x 12, column by column, stage after stage), so that du_k = K_k dz_k + kff_k.
    V_{k+1}(dz) = 0.5 dz' P dz + p' dz is carried back from the z_N block. a, b: the
    Jacobian's nonzeros and the right-hand side (jac dw = b); g: the gradient.

    One stage's step is an SX function with the constant Hessian block and the dynamics'
    pattern built in (only structural nonzeros computed), run over stages N-1 .. 1 by
    `mapaccum` (they share the Hessian block; stage 0's has no state cost) and once more for
    stage 0: a loop over a small body, not the whole horizon unrolled, so its code (the
    virtual machine's or compiled, edge_controller/compiled.py) stays in the CPU's caches
    between control steps."""
    n, nz, nu = layout.n, layout.nz, layout.nu
    ns = nz + nu
    if n < 2 or any(not np.array_equal(layout.hess[k], layout.hess[1]) for k in range(2, n)):
        raise ValueError("stages 1..N-1 must share their Hessian block")
    idx, pos = _stage_pattern(layout, a_sparsity)
    a = casadi.MX.sym("a", a_sparsity.nnz())
    g = casadi.MX.sym("g", n * ns + nz)
    b = casadi.MX.sym("b", n * nz)
    later = list(range(n - 1, 0, -1))  # the loop runs backward in k
    a_st = casadi.reshape(a[casadi.DM(idx[later].T.ravel(order="F").tolist())], len(pos), n - 1)
    g_st = casadi.horzcat(*[g[k * ns : (k + 1) * ns] for k in later])
    b_st = casadi.horzcat(*[b[k * nz : (k + 1) * nz] for k in later])
    v_last = casadi.vertcat(casadi.vec(casadi.DM(layout.hess_last)), g[n * ns :])
    loop = _backward_stage(layout, layout.hess[1], pos).mapaccum("rti_riccati_loop", n - 1)
    vs, gains_later = loop(v_last, a_st, g_st, b_st)
    a0 = a[casadi.DM(idx[0].tolist())]
    _, gain0 = _backward_stage(layout, layout.hess[0], pos)(vs[:, -1], a0, g[:ns], b[:nz])
    gains = casadi.horzcat(gain0, *[gains_later[:, n - 1 - k] for k in range(1, n)])
    out = casadi.vec(gains)
    return casadi.Function("rti_riccati_back", [a, g, b], [out], ["a", "g", "b"], ["gains"])


def forward_function(layout: StageLayout, a_sparsity) -> casadi.Function:
    """The forward pass: (gains, a, b, dz0) -> the QP's step dw without the input boxes, from
    dz_0 (x0 and u_prev against the point the QP was built at)."""
    n, nz, nu = layout.n, layout.nz, layout.nu
    gains = casadi.SX.sym("gains", nu * (nz + 1) * n)
    a = casadi.SX.sym("a", a_sparsity.nnz())
    b = casadi.SX.sym("b", n * nz)
    dz0 = casadi.SX.sym("dz0", nz)
    ms = _stage_dynamics(layout, a_sparsity, a)
    size = nu * (nz + 1)
    z, blocks = dz0, []
    for k in range(n):
        gain = casadi.reshape(gains[k * size : (k + 1) * size], nu, nz + 1)
        du = casadi.mtimes(gain[:, :nz], z) + gain[:, nz]
        blocks += [z, du]
        z = casadi.mtimes(ms[k], casadi.vertcat(z, du)) - b[k * nz : (k + 1) * nz]
    blocks.append(z)
    dw = casadi.densify(casadi.vertcat(*blocks))
    return casadi.Function(
        "rti_riccati_fwd", [gains, a, b, dz0], [dw], ["gains", "a", "b", "dz0"], ["dw"]
    )
