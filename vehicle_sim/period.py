"""The truth model's flight step, compiled with CasADi, over a whole control period at once.

In lockstep (vehicle_sim/lockstep.py) the truth model runs many physics steps per control
period, each a Python RK4 step. The same step (`dynamics.flight_step`, one definition for floats
and symbols), built as a CasADi SX function and unrolled over the period, integrates them in one
call from Python, in a fraction of the Python steps' time (`python -m bench.micro`, rows period,
times both). It models the air
only: the caller checks that no step touched the ground (and falls back to `dynamics.step`,
which has the contact rules, when one did).

Results agree with `dynamics.step` to rounding (a test pins 1e-12), not bit for bit: CasADi
orders the same arithmetic differently. A lockstep run is still repeatable, because which of
the two integrates a step depends only on the run's own (seeded) history.
"""

from __future__ import annotations

import casadi
import numpy as np

from vehicle_sim import dynamics
from vehicle_sim.params import VehicleParams

CASADI_OPS = dynamics.Ops(
    casadi.fmin,
    casadi.fmax,
    lambda v: casadi.if_else(v < 0.0, -1.0, 1.0),
    casadi.sqrt,
)
N_CONSTS = len(dynamics.consts(VehicleParams()))
N_CMD = 5  # unit q_cmd (4) and thrust clipped to 0..1: what dynamics.unpack_cmd returns


def _step_function(dt_s: float) -> casadi.Function:
    x = casadi.SX.sym("x", dynamics.STATE_DIM)
    u = casadi.SX.sym("u", N_CMD)
    wind = casadi.SX.sym("wind", 3)
    c = casadi.SX.sym("c", N_CONSTS)
    xs = [x[i] for i in range(dynamics.STATE_DIM)]
    qc = [u[i] for i in range(4)]
    nxt = dynamics.flight_step(
        xs, qc, u[4], [c[i] for i in range(N_CONSTS)], [wind[i] for i in range(3)], dt_s,
        CASADI_OPS,
    )  # fmt: skip
    return casadi.Function("truth_flight_step", [x, u, wind, c], [casadi.vertcat(*nxt)])


class PeriodIntegrator:
    """`n_steps` flight steps of `params.dt_s` in one call.

    Fill `x0`, `cmds` (n_steps, 5: per step the unit q_cmd and the clipped thrust, as
    `dynamics.unpack_cmd` gives them), `winds` (n_steps, 3: NED wind during each step, m/s)
    and, for a vehicle whose hover thrust drifts, `consts` (n_steps, N_CONSTS: each step's
    `dynamics.consts`; filled for t = 0 here) in place, call `run()`, read `states` (n_steps,
    STATE_DIM; row j is the state after step j). The arrays are bound to the compiled
    function once (CasADi's FunctionBuffer): a plain call converts every argument, which
    costs more than the steps themselves (`python -m bench.micro`, row period, buffer vs call).
    """

    def __init__(self, params: VehicleParams, n_steps: int) -> None:
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        self.n_steps = n_steps
        self.dt_s = params.dt_s
        step = _step_function(params.dt_s)
        x0 = casadi.SX.sym("x0", dynamics.STATE_DIM)
        cmds = casadi.SX.sym("cmds", N_CMD, n_steps)
        winds = casadi.SX.sym("winds", 3, n_steps)
        # An input per step, so a parameter change (or a drift) needs no rebuild.
        c = casadi.SX.sym("c", N_CONSTS, n_steps)
        x, out = x0, []
        for j in range(n_steps):  # unrolled: one flat SX function of ~650 n_steps operations
            x = step(x, cmds[:, j], winds[:, j], c[:, j])
            out.append(x)
        self._fn = casadi.Function("truth_period", [x0, cmds, winds, c], [casadi.horzcat(*out)])
        # Row-major (n, k) arrays hold the column-major nonzeros of the (k, n) symbols.
        self.x0 = np.zeros(dynamics.STATE_DIM)
        self.cmds = np.zeros((n_steps, N_CMD))
        self.winds = np.zeros((n_steps, 3))
        self.consts = np.tile(dynamics.consts(params), (n_steps, 1))
        self.states = np.zeros((n_steps, dynamics.STATE_DIM))
        self._buf, self._eval = self._fn.buffer()
        for i, arr in enumerate((self.x0, self.cmds, self.winds, self.consts)):
            self._buf.set_arg(i, memoryview(arr))
        self._buf.set_res(0, memoryview(self.states))

    def run(self) -> np.ndarray:
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError(f"truth_period failed (return code {self._buf.ret()})")
        return self.states
