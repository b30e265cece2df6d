"""The default MPC solver: Gauss-Newton real-time iteration; the QP solved ahead by a Riccati
feedback law where no input bound is active, by HPIPM where one is.

The input-rate term couples neighbouring stages, so the previous input is carried as three extra
states (8 -> 11) and the problem keeps the banded OCP structure HPIPM needs. One CasADi Function
builds the QP (in the step dw around the warm start) from (w, x0, u_prev, x_ref); HPIPM solves it
through ``casadi.conic``. The cost is exactly quadratic in w, so its Hessian is the constant GN
Hessian; only the dynamics are linearised each step, around the shifted plan (its first state too:
the measured x0 enters through the initial-value bounds only, as in Diehl's RTI). So the
linearisation can be built before x0 arrives (`prepare`: the preparation phase), and with it
the QP's solution without the input boxes as an affine law in x0 (edge_controller/riccati.py).
On arrival (the feedback phase) that law is evaluated at x0; if its inputs keep inside the boxes
it is the QP's exact solution (the QP is convex), else HPIPM solves the boxed QP. The step gives
the same result prepared or not. `python -m bench.micro` (rows mpc feedback, mpc prepare) times
both ways.

With ``disturbance`` (edge_controller/disturbance.py) the Function takes a third argument,
p = [d (3), u_s (3)]: the disturbance estimate the prediction uses and the steady-state input
that replaces u_d in the cost. Without, the paper's problem exactly.
"""

from __future__ import annotations

import casadi
import numpy as np

from edge_controller.compiled import compiled
from edge_controller.model import ND, NU, NX, ModelParams
from edge_controller.mpc_problem import MpcSettings, SolveOut
from edge_controller.rti_functions import NZ as _NZ
from edge_controller.rti_functions import rti_functions


class RtiHpipm:
    """Gauss-Newton real-time iteration; the QP is built by one CasADi Function, solved by the
    Riccati law where no input bound is active and by HPIPM where one is.

    Decision vector w = [z_0, u_0, z_1, u_1, ..., z_N], z_k = [x_k, u_{k-1}] (11), u_k (3).
    Dynamics gaps per stage: [F(x_k, u_k); u_k] - z_{k+1} = 0; z_0 fixed to [x0, u_prev] by its
    bounds. No general constraints (ng = 0): the input limits are HPIPM boxes.
    """

    def __init__(
        self, model: ModelParams, settings: MpcSettings, disturbance: bool = False
    ) -> None:
        n = settings.horizon
        self.disturbance = disturbance
        self.n = n
        self.nw = (n + 1) * _NZ + n * NU
        self.iterations = settings.sqp_iterations
        self.prepared_used = 0  # steps that solved a QP prepared before their state came
        self._prepared: tuple | None = None
        fns = rti_functions(model, settings, disturbance)
        self.qp_data, self.qp = fns.qp_data, fns.qp
        self._lbw, self._ubw = fns.lbw, fns.ubw
        # The linearisation and the law compiled (the same numbers, faster: compiled.py).
        # One library each: the unrolled ones are large (-O0), the backward loop small (-O1).
        (lin_fn,), (backward,), (forward,) = map(compiled, (fns.qp_data, fns.backward, fns.forward))
        self._bind_buffers(lin_fn)
        # The feedback law first (exact while no input bound is active), HPIPM otherwise;
        # False: HPIPM for every QP.
        self.riccati = True
        self.riccati_used = 0  # QPs the feedback law answered
        self._bind_riccati(backward, forward)

    def _bind_buffers(self, lin_fn: casadi.Function) -> None:
        """The QP's numbers live in numpy arrays bound to both compiled functions (CasADi's
        FunctionBuffer): the linearisation writes h, g, a and b where the QP reads them, and the
        QP writes its step where `solve` reads it. Through `Function.__call__` each call would
        convert between numpy, DM and dicts, a sizeable part of the QP's time: `python -m
        bench.micro`, row mpc qp, measures both ways."""
        lin = self.qp_data
        self._w = np.zeros(self.nw)  # the point the QP data were built at
        self._x_ref = np.zeros((self.n, NX))  # row-major (N, 8): the (8, N) symbol's nonzeros
        self._p = np.zeros(ND + NU)  # [d, u_s] (bound only with the disturbance model)
        self._data = {name: np.zeros(lin.nnz_out(name)) for name in ("h", "g", "a")}
        self._data["lbx"], self._data["ubx"] = np.zeros(self.nw), np.zeros(self.nw)
        self._data["lba"] = self._data["uba"] = np.zeros(lin.nnz_out("b"))  # jac dw = b exactly
        self._lin_buf, self._lin_eval = lin_fn.buffer()
        args = (self._w, self._x_ref, self._p) if self.disturbance else (self._w, self._x_ref)
        for i, arr in enumerate(args):
            self._lin_buf.set_arg(i, memoryview(arr))
        for i, name in enumerate(("h", "g", "a", "lba")):
            self._lin_buf.set_res(i, memoryview(self._data[name]))
        qp = self.qp
        self._qp_args = [
            self._data.get(qp.name_in(i), np.zeros(qp.nnz_in(i))) for i in range(qp.n_in())
        ]
        self._qp_res = [np.zeros(qp.nnz_out(i)) for i in range(qp.n_out())]
        self._dw = self._qp_res[qp.index_out("x")]
        for name, arr in zip(qp.name_in(), self._qp_args, strict=True):
            if arr.size != qp.nnz_in(name):
                raise AssertionError(f"QP input {name}: {arr.size} numbers, not {qp.nnz_in(name)}")
        self._qp_buf, self._qp_eval = qp.buffer()
        for i, arr in enumerate(self._qp_args):
            self._qp_buf.set_arg(i, memoryview(arr))

    def _bind_riccati(self, backward: casadi.Function, forward: casadi.Function) -> None:
        """The law reads the QP data where the linearisation wrote them: the backward pass
        writes its gains where the forward pass reads them, and the step lands in `_law_dw`."""
        d = self._data
        self._gains = np.zeros(backward.nnz_out(0))
        self._dz0 = np.zeros(_NZ)
        self._law_dw = np.zeros(self.nw)
        self._back_buf, self._back_eval = backward.buffer()
        for i, arr in enumerate((d["a"], d["g"], d["lba"])):
            self._back_buf.set_arg(i, memoryview(arr))
        self._back_buf.set_res(0, memoryview(self._gains))
        self._fwd_buf, self._fwd_eval = forward.buffer()
        for i, arr in enumerate((self._gains, d["a"], d["lba"], self._dz0)):
            self._fwd_buf.set_arg(i, memoryview(arr))
        self._fwd_buf.set_res(0, memoryview(self._law_dw))

    def _run_qp(self) -> dict:
        """Solve the QP held in the bound arrays; its stats. The HPIPM plugin keeps its own
        pointer tables in the buffer's array of output pointers: after one evaluation the
        answers go elsewhere (ours stay the first one's), so the outputs are bound anew each
        time; the inputs stay put (tests/test_mpc.py checks the answers against plain calls)."""
        buf = self._qp_buf
        for i, arr in enumerate(self._qp_res):
            buf.set_res(i, memoryview(arr))
        self._qp_eval()
        return buf.stats()

    def pack(self, x_plan: np.ndarray, u_plan: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Plan -> decision vector w (the augmented states carry the previous inputs)."""
        stage = np.zeros((self.n + 1, _NZ + NU))
        stage[:, :NX] = x_plan
        stage[0, NX:_NZ] = u_prev
        stage[1:, NX:_NZ] = u_plan
        stage[:-1, _NZ:] = u_plan
        return stage.ravel()[: self.nw]

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Decision vector w -> (x_plan (N+1, 8), u_plan (N, 3))."""
        stage = np.append(w, np.zeros(NU)).reshape(self.n + 1, _NZ + NU)
        return stage[:, :NX].copy(), stage[:-1, _NZ:].copy()

    def bounds(
        self, w: np.ndarray, x0: np.ndarray, u_prev: np.ndarray, out: tuple | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The QP's boxes on dw: the first stage fixed to [x0, u_prev] (the only place x0
        enters: the initial-value embedding), the input limits on the rest. Into `out`'s two
        arrays if given."""
        lbx, ubx = out if out is not None else (np.empty(self.nw), np.empty(self.nw))
        np.subtract(self._lbw, w, out=lbx)
        np.subtract(self._ubw, w, out=ubx)
        lbx[:NX] = ubx[:NX] = x0 - w[:NX]
        lbx[NX:_NZ] = ubx[NX:_NZ] = u_prev - w[NX:_NZ]
        return lbx, ubx

    def _linearise(self, w: np.ndarray, x_ref: np.ndarray, p: np.ndarray | None = None) -> None:
        """The QP data (h, g, a, b) at w, into the bound arrays (p: [d, u_s], see the module)."""
        self._w[:] = w
        self._x_ref[:] = x_ref
        if p is not None:
            self._p[:] = p
        self._lin_eval()
        if self._lin_buf.ret() != 0:
            raise RuntimeError(f"rti_linearise failed (return code {self._lin_buf.ret()})")

    def prepare(self, u_prev, x_ref, x_guess, u_guess, p=None) -> None:
        w = self.pack(x_guess, u_guess, u_prev)
        self._linearise(w, x_ref, p)
        if self.riccati:
            self._backward()
        self._prepared = (x_guess, u_guess, u_prev.copy(), x_ref.copy(), _copy(p))

    def _backward(self) -> None:
        """The law's gains for the QP held in the bound arrays."""
        self._back_eval()
        if self._back_buf.ret() != 0:
            raise RuntimeError(f"rti_riccati_back failed (return code {self._back_buf.ret()})")

    def _law_step(self, w: np.ndarray, x0: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """The step from x0 by the gains held (the QP built at w), its boxes unchecked."""
        np.subtract(x0, w[:NX], out=self._dz0[:NX])
        np.subtract(u_prev, w[NX:_NZ], out=self._dz0[NX:])
        self._fwd_eval()
        if self._fwd_buf.ret() != 0:
            raise RuntimeError(f"rti_riccati_fwd failed (return code {self._fwd_buf.ret()})")
        return self._law_dw

    def warm(self, x0: np.ndarray, u_prev: np.ndarray) -> None:
        """The prepared law's step from x0 and its box check, into scratch arrays that a solve
        writes before it reads: nothing of the preparation or the next solve changes."""
        if self._prepared is not None and self.riccati:
            self._within_boxes(self._law_step(self._w, x0, u_prev))

    def _take_prepared(self, x_guess, u_guess, u_prev, x_ref, p=None) -> bool:
        """True if the bound arrays hold the QP (and the law) prepared for exactly these
        arguments (the guess: the same arrays)."""
        prep, self._prepared = self._prepared, None
        if prep is None:
            return False
        px, pu, pp, pr, pd = prep
        same = px is x_guess and pu is u_guess and _same(pp, u_prev) and _same(pr, x_ref)
        same = same and (pd is None if p is None else _same(pd, p))
        self.prepared_used += same
        return same

    def _within_boxes(self, dw: np.ndarray) -> bool:
        """dw's inputs inside the QP's boxes (the only bounded entries but z_0's)."""
        n, ns = self.n, _NZ + NU

        def inputs(v: np.ndarray) -> np.ndarray:  # a view: stage by stage, the u columns
            return v[: n * ns].reshape(n, ns)[:, _NZ:]

        u = inputs(dw)
        return bool(
            (u >= inputs(self._data["lbx"])).all() and (u <= inputs(self._data["ubx"])).all()
        )

    def solve(self, x0, x_ref, u_prev, x_guess, u_guess, p=None) -> SolveOut:
        prepared = self._take_prepared(x_guess, u_guess, u_prev, x_ref, p)
        w = self._w.copy() if prepared else self.pack(x_guess, u_guess, u_prev)
        iters = 0
        status, success = "", True
        bound_out = (self._data["lbx"], self._data["ubx"])
        for _ in range(self.iterations):
            if not prepared:
                self._linearise(w, x_ref, p)
                if self.riccati:
                    self._backward()
            prepared = False
            self.bounds(w, x0, u_prev, out=bound_out)
            dw = self._law_step(w, x0, u_prev) if self.riccati else None
            if dw is not None and self._within_boxes(dw):
                self.riccati_used += 1
                status = "riccati"  # no input bound active: the QP's exact solution
            else:
                stats = self._run_qp()
                iters += int(stats.get("iter_count", 0))
                status = str(stats.get("return_status", stats.get("unified_return_status", "")))
                success = success and bool(stats.get("success", False))
                dw = self._dw
            w = w + dw
        x_plan, u_plan = self.unpack(w)
        return SolveOut(x_plan, u_plan, status, success, iters)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit the same numbers (what a preparation must match to be used)."""
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _copy(p):
    return None if p is None else np.array(p, dtype=float)
