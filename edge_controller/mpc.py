"""Nonlinear MPC for the paper's 8-state quadrotor model, with a deadline-aware fallback policy.

Cost (paper), inputs u_0..u_{N-1}, predicted states x_1..x_N, u_{-1} = the input applied last:

    J = sum_{j=1..N} |x_d,j - x_j|^2_Qx + |u_d - u_{j-1}|^2_Qu + |u_{j-1} - u_{j-2}|^2_Qdu
        + |x_d,N - x_N|^2_Qf                      (Qf optional, default none)

with u_d = [g, 0, 0] and forward-Euler prediction of step ``dt_pred_s``.

Solvers:

* ``"rti_hpipm"`` (default): Gauss-Newton real-time iteration. The input-rate term couples
  neighbouring stages, so the previous input is carried as three extra states (8 -> 11) and the
  problem keeps the banded OCP structure HPIPM needs. One CasADi Function builds the QP (in the
  step dw around the warm start) from (w, x0, u_prev, x_ref); HPIPM solves it through
  ``casadi.conic``. The cost is exactly quadratic in w, so its Hessian is the constant GN Hessian;
  only the dynamics are linearised each step, around the shifted plan (its first state too: the
  measured x0 enters through the initial-value bounds only, as in Diehl's RTI). So the
  linearisation can be built before x0 arrives (``Mpc.prepare``: the preparation phase); the
  step then only solves the QP (the feedback phase), and gives the same result either way.
* ``"opti_ipopt"``: the reference, casadi.Opti + ipopt solved to convergence, warm-started.

Fallback (issue text): warm start from the shifted previous solution; if a solve fails or runs past
its deadline, send the next input of the previous plan, never a NaN, and count it. When no plan is
left, send hover u_d.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi
import numpy as np

from configs.loader import check_finite, check_range
from edge_controller.model import NU, NX, ModelParams, euler_step_casadi

SOLVERS = ("rti_hpipm", "opti_ipopt")
HORIZON_RANGE = (20, 100)
_NZ = NX + NU  # augmented state of the RTI: [x, u_{k-1}]
_HPIPM_INF = 1e4  # HPIPM boxes for "unbounded": 1e8 made HPIPM hit its iteration limit every QP


@dataclass(frozen=True)
class MpcSettings:
    """Tuning and solver settings. Weights are diagonals (order as the state/input vectors)."""

    horizon: int = 40  # N, number of prediction steps, in HORIZON_RANGE
    dt_pred_s: float = 0.05  # prediction (Euler) step, s; N=40 looks 2.0 s ahead
    # Stage state weights on [px, py, pz, vx, vy, vz, roll, pitch]: 1/m^2, s^2/m^2, 1/rad^2.
    q_x: tuple[float, ...] = (60.0, 60.0, 80.0, 8.0, 8.0, 10.0, 1.0, 1.0)
    # Weights on u - u_d, [T, roll_d, pitch_d]: s^4/m^2, 1/rad^2. Small: u_d is not a target.
    q_u: tuple[float, ...] = (0.05, 1.0, 1.0)
    # Weights on the input change per prediction step, same units as q_u.
    q_du: tuple[float, ...] = (0.2, 6.0, 6.0)
    # Optional terminal state weight: None, 8 diagonal weights, or an 8x8 (numpy) matrix.
    q_f: tuple[float, ...] | np.ndarray | None = None
    thrust_min_mps2: float = 2.0  # lower bound on mass-normalised thrust, m/s^2
    thrust_max_mps2: float = 18.0  # upper bound on mass-normalised thrust, m/s^2
    max_tilt_rad: float = 0.5  # bound on |roll_d| and |pitch_d|, rad
    solver: str = "rti_hpipm"  # one of SOLVERS
    deadline_s: float | None = None  # solve wall-time budget, s; None = no deadline
    # Control period, s: how far to shift the warm start and to walk the plan per step.
    # None means "equal to dt_pred_s" (shift one whole prediction stage).
    control_period_s: float | None = None
    sqp_iterations: int = 1  # Gauss-Newton iterations per step for rti_hpipm (1 = RTI)
    qp_max_iter: int = 50  # HPIPM interior-point iteration limit per QP

    def __post_init__(self) -> None:
        check_finite(self)  # the `not x > 0` checks below let inf through
        lo, hi = HORIZON_RANGE
        if not isinstance(self.horizon, int) or not lo <= self.horizon <= hi:
            raise ValueError(f"horizon must be an int in [{lo}, {hi}], got {self.horizon!r}")
        if not self.dt_pred_s > 0.0:
            raise ValueError(f"dt_pred_s must be > 0, got {self.dt_pred_s!r}")
        for name, n in (("q_x", NX), ("q_u", NU), ("q_du", NU)):
            _check_weights(name, getattr(self, name), n)
        if self.q_f is not None:
            qf = np.asarray(self.q_f, dtype=float)
            if qf.shape == (NX,):
                _check_weights("q_f", qf, NX)
            elif qf.shape != (NX, NX) or not np.all(np.isfinite(qf)):
                raise ValueError(f"q_f must be None, {NX} weights or a finite {NX}x{NX} matrix")
        check_range("thrust_min_mps2", self.thrust_min_mps2, 0.0, 100.0, "m/s^2")
        check_range("thrust_max_mps2", self.thrust_max_mps2, 0.0, 100.0, "m/s^2")
        if not self.thrust_min_mps2 < self.thrust_max_mps2:
            raise ValueError("thrust_min_mps2 must be < thrust_max_mps2")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"max_tilt_rad must be in (0, pi/2), got {self.max_tilt_rad!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.deadline_s is not None and not self.deadline_s > 0.0:
            raise ValueError(f"deadline_s must be None or > 0, got {self.deadline_s!r}")
        if self.control_period_s is not None and not self.control_period_s > 0.0:
            raise ValueError(f"control_period_s must be None or > 0, got {self.control_period_s!r}")
        if not isinstance(self.sqp_iterations, int) or self.sqp_iterations < 1:
            raise ValueError(f"sqp_iterations must be an int >= 1, got {self.sqp_iterations!r}")
        if not isinstance(self.qp_max_iter, int) or self.qp_max_iter < 1:
            raise ValueError(f"qp_max_iter must be an int >= 1, got {self.qp_max_iter!r}")

    @property
    def horizon_s(self) -> float:
        """How far the prediction looks ahead, s."""
        return self.horizon * self.dt_pred_s

    @property
    def period_s(self) -> float:
        """The control period used for shifting, s."""
        return self.dt_pred_s if self.control_period_s is None else self.control_period_s

    def reference_offsets_s(self) -> np.ndarray:
        """Times of the reference rows x_1..x_N after the state x0 stands for, s (one per stage)."""
        return self.dt_pred_s * np.arange(1, self.horizon + 1)


def _check_weights(name: str, values, n: int) -> None:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ValueError(f"{name} must be {n} finite non-negative weights, got {values!r}")


@dataclass
class MpcResult:
    """What one control step returns."""

    u: np.ndarray  # (3,) the input to send now; always finite
    u_plan: np.ndarray  # (N, 3) the plan in use, starting with u
    x_plan: np.ndarray  # (N+1, 8) its predicted states, x_plan[0] the current (planned) state
    source: str  # "solve" | "fallback_plan" | "fallback_hover"
    status: str  # the solver's status text (or the exception / deadline reason)
    success: bool  # True when the solve succeeded within its deadline
    solve_time_s: float  # wall time of the solver call(s), s (time.perf_counter)
    iterations: int  # solver iterations (QP interior-point iterations for rti_hpipm)


@dataclass
class _SolveOut:
    """A solver's raw answer on one problem."""

    x_plan: np.ndarray  # (N+1, 8)
    u_plan: np.ndarray  # (N, 3)
    status: str
    success: bool
    iterations: int


def weight_matrices(
    settings: MpcSettings,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(Qx 8x8, Qu 3x3, Qdu 3x3, Qf 8x8 or None) from the settings' weights."""
    qf = None
    if settings.q_f is not None:
        qf_arr = np.asarray(settings.q_f, dtype=float)
        qf = np.diag(qf_arr) if qf_arr.ndim == 1 else 0.5 * (qf_arr + qf_arr.T)
    return (
        np.diag(np.asarray(settings.q_x, dtype=float)),
        np.diag(np.asarray(settings.q_u, dtype=float)),
        np.diag(np.asarray(settings.q_du, dtype=float)),
        qf,
    )


def shift_plan(
    x_plan: np.ndarray, u_plan: np.ndarray, stages: float
) -> tuple[np.ndarray, np.ndarray]:
    """The plan moved ``stages`` (may be fractional) prediction steps forward, ends held.

    Used both for the warm start and for reading "the next input" after a fallback; linear
    interpolation between stages lets the control period differ from the prediction step.
    """
    n = u_plan.shape[0]
    whole = int(stages)
    if whole == stages and whole >= 0:  # the common case (period = prediction step): slices
        k_x, k_u = min(whole, n), min(whole, n - 1)
        x = np.concatenate([x_plan[k_x:], np.repeat(x_plan[-1:], k_x, axis=0)])
        u = np.concatenate([u_plan[k_u:], np.repeat(u_plan[-1:], k_u, axis=0)])
        return x, u

    def _interp(a: np.ndarray, last: int) -> np.ndarray:
        t = np.minimum(np.arange(a.shape[0]) + stages, last)
        i0 = np.floor(t).astype(int)
        i1 = np.minimum(i0 + 1, last)
        frac = (t - i0)[:, None]
        return (1.0 - frac) * a[i0] + frac * a[i1]

    return _interp(x_plan, n), _interp(u_plan, n - 1)


class _RtiHpipm:
    """Gauss-Newton real-time iteration; the QP is built by one CasADi Function, solved by HPIPM.

    Decision vector w = [z_0, u_0, z_1, u_1, ..., z_N], z_k = [x_k, u_{k-1}] (11), u_k (3).
    Dynamics gaps per stage: [F(x_k, u_k); u_k] - z_{k+1} = 0; z_0 fixed to [x0, u_prev] by its
    bounds. No general constraints (ng = 0): the input limits are HPIPM boxes.
    """

    def __init__(self, model: ModelParams, settings: MpcSettings) -> None:
        n = settings.horizon
        self.n = n
        self.nw = (n + 1) * _NZ + n * NU
        self.iterations = settings.sqp_iterations
        self.prepared_used = 0  # steps that solved a QP prepared before their state came
        self._prepared: tuple | None = None
        qx, qu, qdu, qf = weight_matrices(settings)
        f_step = euler_step_casadi(model, settings.dt_pred_s)
        z = casadi.SX.sym("z", _NZ)
        u = casadi.SX.sym("u", NU)
        f_aug = casadi.Function("F_aug", [z, u], [casadi.vertcat(f_step(z[:NX], u), u)])

        w = casadi.SX.sym("w", self.nw)
        x_ref = casadi.SX.sym("x_ref", NX, n)  # column j-1 is the reference for x_j
        stage = casadi.reshape(casadi.vertcat(w, casadi.SX.zeros(NU)), _NZ + NU, n + 1)
        zs = stage[:_NZ, :]  # (11, N+1)
        us = stage[_NZ:, :n]  # (3, N)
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

        lbw = np.full((n + 1, _NZ + NU), -np.inf)
        ubw = np.full((n + 1, _NZ + NU), np.inf)
        lbw[:, _NZ:] = [settings.thrust_min_mps2, -settings.max_tilt_rad, -settings.max_tilt_rad]
        ubw[:, _NZ:] = [settings.thrust_max_mps2, settings.max_tilt_rad, settings.max_tilt_rad]
        self._lbw, self._ubw = lbw.ravel()[: self.nw], ubw.ravel()[: self.nw]
        # The QP in the step dw: 0.5 dw' H dw + grad' dw, jac dw = -gaps, and the boxes of
        # `bounds` (numpy: x0 and u_prev only fix the first stage). Dense g and b: the QP's
        # inputs are, and the buffers below hold every number.
        self.qp_data = casadi.Function(
            "rti_qp_data",
            [w, x_ref],
            [hess, casadi.densify(grad), jac, casadi.densify(-gaps)],
            ["w", "x_ref"],
            ["h", "g", "a", "b"],
        )
        self.qp = casadi.conic(
            "rti_qp",
            "hpipm",
            {"h": hess.sparsity(), "a": jac.sparsity()},
            {
                "N": n,
                "nx": [_NZ] * (n + 1),
                "nu": [NU] * n + [0],
                "ng": [0] * (n + 1),
                "inf": _HPIPM_INF,
                # speed_abs: same iterations and plans as "speed" here (bench.mpc: tracking
                # equal to 1e-3 m), 15 % less time per QP (0.44 vs 0.51 ms median at N = 20).
                # mu0 = 1: the QP is in the step dw from a shifted plan, so its start is close;
                # HPIPM then needs 2 interior-point iterations instead of 3 (dw within 3e-8 of
                # the default's on 60 QPs of a circle; the dense-solver test holds at 1e-5).
                "hpipm": {"mode": "speed_abs", "iter_max": settings.qp_max_iter, "mu0": 1.0},
                "error_on_fail": False,
            },
        )
        self._bind_buffers()

    def _bind_buffers(self) -> None:
        """The QP's numbers live in numpy arrays bound to both compiled functions (CasADi's
        FunctionBuffer): the linearisation writes h, g, a and b where the QP reads them, and the
        QP writes its step where `solve` reads it. Called through `Function.__call__`, the
        same QP took 1.4-2.2x as long (conversions between numpy, DM and dicts; `python -m
        bench.micro`, row mpc qp, over several runs)."""
        lin = self.qp_data
        self._w = np.zeros(self.nw)  # the point the QP data were built at
        self._x_ref = np.zeros((self.n, NX))  # row-major (N, 8): the (8, N) symbol's nonzeros
        self._data = {name: np.zeros(lin.nnz_out(name)) for name in ("h", "g", "a")}
        self._data["lbx"], self._data["ubx"] = np.zeros(self.nw), np.zeros(self.nw)
        self._data["lba"] = self._data["uba"] = np.zeros(lin.nnz_out("b"))  # jac dw = b exactly
        self._lin_buf, self._lin_eval = lin.buffer()
        for i, arr in enumerate((self._w, self._x_ref)):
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

    def _linearise(self, w: np.ndarray, x_ref: np.ndarray) -> None:
        """The QP data (h, g, a, b) at w, into the bound arrays."""
        self._w[:] = w
        self._x_ref[:] = x_ref
        self._lin_eval()
        if self._lin_buf.ret() != 0:
            raise RuntimeError(f"rti_linearise failed (return code {self._lin_buf.ret()})")

    def prepare(self, u_prev, x_ref, x_guess, u_guess) -> None:
        w = self.pack(x_guess, u_guess, u_prev)
        self._linearise(w, x_ref)
        self._prepared = (x_guess, u_guess, u_prev.copy(), x_ref.copy())

    def _take_prepared(self, x_guess, u_guess, u_prev, x_ref) -> bool:
        """True if the bound arrays hold the QP prepared for exactly these arguments (the
        guess: the same arrays)."""
        prep, self._prepared = self._prepared, None
        if prep is None:
            return False
        px, pu, pp, pr = prep
        same = px is x_guess and pu is u_guess
        same = same and np.array_equal(pp, u_prev) and np.array_equal(pr, x_ref)
        self.prepared_used += same
        return same

    def solve(self, x0, x_ref, u_prev, x_guess, u_guess) -> _SolveOut:
        prepared = self._take_prepared(x_guess, u_guess, u_prev, x_ref)
        w = self._w.copy() if prepared else self.pack(x_guess, u_guess, u_prev)
        iters = 0
        status, success = "", True
        bound_out = (self._data["lbx"], self._data["ubx"])
        for _ in range(self.iterations):
            if not prepared:
                self._linearise(w, x_ref)
            prepared = False
            self.bounds(w, x0, u_prev, out=bound_out)
            stats = self._run_qp()
            iters += int(stats.get("iter_count", 0))
            status = str(stats.get("return_status", stats.get("unified_return_status", "")))
            success = success and bool(stats.get("success", False))
            w = w + self._dw
        x_plan, u_plan = self.unpack(w)
        return _SolveOut(x_plan, u_plan, status, success, iters)


class _OptiIpopt:
    """The reference: casadi.Opti + ipopt on the same problem, solved to convergence."""

    def __init__(self, model: ModelParams, settings: MpcSettings) -> None:
        n = settings.horizon
        qx, qu, qdu, qf = weight_matrices(settings)
        f_step = euler_step_casadi(model, settings.dt_pred_s)
        opti = casadi.Opti()
        xs = opti.variable(NX, n + 1)
        us = opti.variable(NU, n)
        self.p_x0 = opti.parameter(NX)
        self.p_u_prev = opti.parameter(NU)
        self.p_x_ref = opti.parameter(NX, n)
        u_d = casadi.DM(model.hover_input())
        opti.subject_to(xs[:, 0] == self.p_x0)
        cost = 0
        for k in range(n):
            opti.subject_to(xs[:, k + 1] == f_step(xs[:, k], us[:, k]))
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

    def solve(self, x0, x_ref, u_prev, x_guess, u_guess) -> _SolveOut:
        opti = self.opti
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
        return _SolveOut(
            x_plan,
            u_plan,
            str(stats.get("return_status", "")),
            bool(stats.get("success", False)),
            int(stats.get("iter_count", 0)),
        )


def _make_solver(model: ModelParams, settings: MpcSettings):
    if settings.solver == "rti_hpipm":
        return _RtiHpipm(model, settings)
    return _OptiIpopt(model, settings)


@dataclass
class _Plan:
    """The plan in use and how many control periods ago it was made."""

    x: np.ndarray  # (N+1, 8)
    u: np.ndarray  # (N, 3)
    age: int = 0  # control steps since the solve that produced it


@dataclass
class Mpc:
    """One MPC instance: call ``step`` once per control period with the measured state."""

    model: ModelParams
    settings: MpcSettings
    misses: int = field(default=0, init=False)  # solves discarded for passing the deadline
    failures: int = field(default=0, init=False)  # solves that failed or gave non-finite output

    def __post_init__(self) -> None:
        self._solver = _make_solver(self.model, self.settings)
        self._u_hover = self.model.hover_input()
        self._plan: _Plan | None = None
        self._next_guess: tuple | None = None  # (plan, its age, x_guess, u_guess) from prepare

    @property
    def prepared_used(self) -> int:
        """Steps whose linearisation was prepared ahead (`prepare`)."""
        return getattr(self._solver, "prepared_used", 0)

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    def reset(self) -> None:
        """Forget the plan and the counters (e.g. when the vehicle re-arms)."""
        self._plan = None
        self.misses = 0
        self.failures = 0

    def warmup(self) -> None:
        """One throw-away solve at hover: the first solve pays for allocation (50-700 ms)."""
        n = self.settings.horizon
        x0 = np.zeros(NX)
        self._solver.solve(
            x0,
            np.zeros((n, NX)),
            self._u_hover,
            np.zeros((n + 1, NX)),
            np.tile(self._u_hover, (n, 1)),
        )

    def prepare(self, x_ref: np.ndarray, u_prev: np.ndarray) -> bool:
        """The preparation phase of the next step: its linearisation, built now from the plan
        (the next step's warm start), `x_ref` and `u_prev` it will be called with. The next
        `step` uses it if those match, so its result is the same as without; False if there
        is nothing to prepare from (no plan, or not the RTI solver)."""
        if self._plan is None or not isinstance(self._solver, _RtiHpipm):
            return False
        x_guess, u_guess = self._guess(None)
        self._next_guess = (self._plan, self._plan.age, x_guess, u_guess)
        self._solver.prepare(
            _checked("u_prev", u_prev, (NU,)),
            _checked("x_ref", x_ref, (self.settings.horizon, NX)),
            x_guess,
            u_guess,
        )
        return True

    def _guess(self, x0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        n = self.settings.horizon
        if self._plan is None:
            return np.tile(x0, (n + 1, 1)), np.tile(self._u_hover, (n, 1))
        stages = (self._plan.age + 1) * self.settings.period_s / self.settings.dt_pred_s
        return shift_plan(self._plan.x, self._plan.u, stages)

    def step(self, x0: np.ndarray, x_ref: np.ndarray, u_prev: np.ndarray) -> MpcResult:
        """Solve for the input to send now; on failure or deadline miss, fall back (see module).

        x0: measured state (8,); x_ref: (N, 8) references for x_1..x_N (one per dt_pred_s);
        u_prev: the input applied last (3,). Non-finite or mis-shaped arguments are a caller bug
        and raise ValueError before anything is solved.
        """
        n = self.settings.horizon
        x0 = _checked("x0", x0, (NX,))
        x_ref = _checked("x_ref", x_ref, (n, NX))
        u_prev = _checked("u_prev", u_prev, (NU,))

        nxt, self._next_guess = self._next_guess, None
        if nxt is not None and nxt[0] is self._plan and nxt[1] == self._plan.age:
            x_guess, u_guess = nxt[2], nxt[3]  # what _guess would give: made by prepare()
        else:
            x_guess, u_guess = self._guess(x0)
        t0 = time.perf_counter()
        try:
            out: _SolveOut | None = self._solver.solve(x0, x_ref, u_prev, x_guess, u_guess)
            error = ""
        except Exception as exc:  # any solver error means "use the fallback"
            out, error = None, f"exception: {exc!r}"
        solve_time = time.perf_counter() - t0

        if out is None or not out.success:
            self.failures += 1
            status = error or (out.status if out is not None else "")
            return self._fallback(x0, status, solve_time, out.iterations if out else 0)
        if not (np.all(np.isfinite(out.u_plan)) and np.all(np.isfinite(out.x_plan))):
            self.failures += 1
            return self._fallback(x0, f"non-finite output ({out.status})", solve_time, 0)
        deadline = self.settings.deadline_s
        if deadline is not None and solve_time > deadline:
            self.misses += 1
            status = f"deadline miss {solve_time * 1e3:.3f} ms > {deadline * 1e3:.3f} ms"
            return self._fallback(x0, status, solve_time, out.iterations)

        self._plan = _Plan(out.x_plan, out.u_plan)
        return MpcResult(
            u=out.u_plan[0].copy(),
            u_plan=out.u_plan,
            x_plan=out.x_plan,
            source="solve",
            status=out.status,
            success=True,
            solve_time_s=solve_time,
            iterations=out.iterations,
        )

    def replay_fallback(self, x0: np.ndarray) -> MpcResult:
        """What step() returns after a failed or late solve, without solving: for replaying a
        log in which that happened (the plan walk and its counters advance the same way)."""
        return self._fallback(_checked("x0", x0, (NX,)), "replayed fallback", 0.0, 0)

    def _fallback(self, x0: np.ndarray, status: str, solve_time: float, iters: int) -> MpcResult:
        """Next input of the previous plan if any is left, otherwise hover."""
        n = self.settings.horizon
        plan = self._plan
        if plan is not None:
            plan.age += 1
            # the stage whose (piecewise-constant) input covers "now"; 1e-9 absorbs rounding
            elapsed = plan.age * self.settings.period_s / self.settings.dt_pred_s
            index = int(math.floor(elapsed + 1e-9))
            if index < n:
                u_plan = np.vstack([plan.u[index:], np.tile(self._u_hover, (index, 1))])
                x_plan = np.vstack([plan.x[index:], np.tile(plan.x[-1], (index, 1))])
                return MpcResult(
                    u_plan[0].copy(),
                    u_plan,
                    x_plan,
                    "fallback_plan",
                    status,
                    False,
                    solve_time,
                    iters,
                )
            self._plan = None
        return MpcResult(
            self._u_hover.copy(),
            np.tile(self._u_hover, (n, 1)),
            np.tile(x0, (n + 1, 1)),
            "fallback_hover",
            status,
            False,
            solve_time,
            iters,
        )


def _checked(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values: {arr!r}")
    return arr
