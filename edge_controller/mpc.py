"""The MPC the edge runs each control period: the chosen solver behind a deadline-aware fallback.

The problem and its settings are in `edge_controller.mpc_problem`; the solvers in
`edge_controller.rti_hpipm` (default) and `edge_controller.opti_ipopt` (reference).

Fallback: warm start from the shifted previous solution; if a solve fails or runs past its
deadline, send the next input of the previous plan, never a NaN, and count it. When no plan is
left, send hover u_d.

Offset-free (``disturbance``): each step takes the estimator's disturbance d; the prediction
uses it, and the hover input and the reference attitude become the steady state that holds the
vehicle against it (`edge_controller.disturbance.targets`).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from edge_controller import disturbance as dist
from edge_controller.model import D_NOMINAL, NU, NX, ModelParams
from edge_controller.mpc_problem import MpcSettings, SolveOut
from edge_controller.opti_ipopt import OptiIpopt
from edge_controller.rti_hpipm import RtiHpipm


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
        i0, i1, frac = _shift_weights(a.shape[0], stages, last)
        return (1.0 - frac) * a[i0] + frac * a[i1]

    return _interp(x_plan, n), _interp(u_plan, n - 1)


@functools.lru_cache(maxsize=64)
def _shift_weights(
    rows: int, stages: float, last: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows and weights of a fractional shift (the same few each flight: computed once)."""
    t = np.minimum(np.arange(rows) + stages, last)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, last)
    return i0, i1, (t - i0)[:, None]


def _make_solver(model: ModelParams, settings: MpcSettings, disturbance: bool):
    if settings.solver == "rti_hpipm":
        return RtiHpipm(model, settings, disturbance)
    return OptiIpopt(model, settings, disturbance)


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
    disturbance: bool = False  # offset-free: step() takes the disturbance estimate d
    misses: int = field(default=0, init=False)  # solves discarded for passing the deadline
    failures: int = field(default=0, init=False)  # solves that failed or gave non-finite output

    def __post_init__(self) -> None:
        self._solver = _make_solver(self.model, self.settings, self.disturbance)
        self._u_hover = self.model.hover_input()
        self._p = None  # [d, u_s] of the last step (disturbance model only)
        self._plan: _Plan | None = None
        self._next_guess: tuple | None = None  # (plan, its age, x_guess, u_guess) from prepare
        self._targets_memo: tuple | None = None  # the last (key, x_ref, p, u_s) of _targets

    @property
    def prepared_used(self) -> int:
        """Steps whose linearisation was prepared ahead (`prepare`)."""
        return getattr(self._solver, "prepared_used", 0)

    @property
    def riccati_used(self) -> int:
        """QPs the RTI's feedback law answered (no input bound active), not HPIPM."""
        return getattr(self._solver, "riccati_used", 0)

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    def reset(self) -> None:
        """Forget the plan and the counters (e.g. when the vehicle re-arms)."""
        self._plan = None
        self.misses = 0
        self.failures = 0

    def warmup(self) -> None:
        """One throw-away solve at hover: the first solve pays for allocation, many
        control periods long."""
        n = self.settings.horizon
        x0 = np.zeros(NX)
        x_ref, p = self._targets(np.zeros((n, NX)), None)
        self._solver.solve(
            x0,
            x_ref,
            self._u_hover,
            np.zeros((n + 1, NX)),
            np.tile(self._u_hover, (n, 1)),
            *p,
        )

    def _targets(self, x_ref: np.ndarray, d: np.ndarray | None) -> tuple[np.ndarray, tuple]:
        """The reference and the solver's extra argument for disturbance d: with the model,
        the attitude rows shifted by the steady-state tilt and (p,) = ([d, u_s],); else as is
        and ()."""
        if not self.disturbance:
            return x_ref, ()
        # A step asks for what its preparation asked for (the same rows and estimate).
        key = (x_ref.tobytes(), None if d is None else np.asarray(d, dtype=float).tobytes())
        memo = self._targets_memo
        if memo is not None and memo[0] == key:
            self._u_hover = memo[3]
            return memo[1], memo[2]
        d = dist.clipped(np.array(D_NOMINAL) if d is None else d)
        u_s, roll, pitch = dist.targets(self.model, d)
        x_ref = np.array(x_ref, dtype=float)
        x_ref[:, 6] += roll
        x_ref[:, 7] += pitch
        self._u_hover = u_s
        p = (np.concatenate([d, u_s]),)
        self._targets_memo = (key, x_ref, p, u_s)
        return x_ref, p

    def prepare(self, x_ref: np.ndarray, u_prev: np.ndarray, d: np.ndarray | None = None) -> bool:
        """The preparation phase of the next step: its linearisation, built now from the plan
        (the next step's warm start), `x_ref` and `u_prev` it will be called with. The next
        `step` uses it if those match, so its result is the same as without; False if there
        is nothing to prepare from (no plan, or not the RTI solver)."""
        if self._plan is None or not isinstance(self._solver, RtiHpipm):
            return False
        x_guess, u_guess = self._guess(None)
        self._next_guess = (self._plan, self._plan.age, x_guess, u_guess)
        x_ref, p = self._targets(_checked("x_ref", x_ref, (self.settings.horizon, NX)), d)
        self._solver.prepare(_checked("u_prev", u_prev, (NU,)), x_ref, x_guess, u_guess, *p)
        return True

    def warm(self, x0: np.ndarray, u_prev: np.ndarray) -> None:
        """The prepared feedback law at x0, its answer dropped (`ControlStep.warm`)."""
        if isinstance(self._solver, RtiHpipm):
            self._solver.warm(x0, u_prev)

    def _guess(self, x0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        n = self.settings.horizon
        if self._plan is None:
            return np.tile(x0, (n + 1, 1)), np.tile(self._u_hover, (n, 1))
        stages = (self._plan.age + 1) * self.settings.period_s / self.settings.dt_pred_s
        return shift_plan(self._plan.x, self._plan.u, stages)

    def step(
        self,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_prev: np.ndarray,
        d: np.ndarray | None = None,
    ) -> MpcResult:
        """Solve for the input to send now; on failure or deadline miss, fall back (see module).

        x0: measured state (8,); x_ref: (N, 8) references for x_1..x_N (one per dt_pred_s);
        u_prev: the input applied last (3,); d: the disturbance estimate (with the disturbance
        model; None: nominal). Non-finite or mis-shaped arguments are a caller bug and raise
        ValueError before anything is solved.
        """
        n = self.settings.horizon
        x0 = _checked("x0", x0, (NX,))
        x_ref = _checked("x_ref", x_ref, (n, NX))
        u_prev = _checked("u_prev", u_prev, (NU,))
        x_ref, p = self._targets(x_ref, d)

        nxt, self._next_guess = self._next_guess, None
        if nxt is not None and nxt[0] is self._plan and nxt[1] == self._plan.age:
            x_guess, u_guess = nxt[2], nxt[3]  # what _guess would give: made by prepare()
        else:
            x_guess, u_guess = self._guess(x0)
        t0 = time.perf_counter()
        try:
            out: SolveOut | None = self._solver.solve(x0, x_ref, u_prev, x_guess, u_guess, *p)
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
