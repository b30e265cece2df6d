"""One physics step of K vehicles in one compiled call: the truth model's flight step
(`dynamics.flight_step`, compiled as in vehicle_sim/period.py) mapped over the K with CasADi's
`Function.map`.

A process that flies K vehicles in real time steps them all on each physics tick; one call for
the K replaces K Python RK4 steps (`python -m bench.micro`, row fleet step, times both). Like the
compiled period it models the air only: a vehicle on or touching the ground is stepped by
`dynamics.step`, which has the contact rules (the caller's `VehicleCore.integrate`).
Results agree with `dynamics.step` to rounding, not bit for bit (CasADi orders the arithmetic
differently); real-time flights are not bit-repeatable anyway.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vehicle_sim import dynamics
from vehicle_sim.params import VehicleParams
from vehicle_sim.period import N_CMD, N_CONSTS, step_function


class BatchStep:
    """Fill row i of `x`, `cmds` (unit q_cmd and clipped thrust, as `dynamics.unpack_cmd`
    gives them) and `winds` (NED m/s) for vehicle i, call `run()`, read `states` row i."""

    def __init__(self, params: Sequence[VehicleParams]) -> None:
        k = len(params)
        if k < 1:
            raise ValueError("a batch needs at least one vehicle")
        dts = {p.dt_s for p in params}
        if len(dts) != 1:
            raise ValueError(f"the vehicles of one batch need one physics rate, got {sorted(dts)}")
        self.k = k
        self.dt_s = dts.pop()
        fn = step_function(self.dt_s).map(k)
        # Row-major (k, n) arrays hold the column-major nonzeros of the (n, k) symbols.
        self.x = np.zeros((k, dynamics.STATE_DIM))
        self.cmds = np.zeros((k, N_CMD))
        self.winds = np.zeros((k, 3))
        self.consts = np.array([dynamics.consts(p) for p in params], dtype=float)
        assert self.consts.shape == (k, N_CONSTS)
        self.states = np.zeros((k, dynamics.STATE_DIM))
        self.unpacked: list = [None] * k  # the command each row of `cmds` holds (the caller's)
        self._fn = fn  # the buffer refers to it: keep it alive
        self._buf, self._eval = fn.buffer()
        for i, arr in enumerate((self.x, self.cmds, self.winds, self.consts)):
            self._buf.set_arg(i, memoryview(arr))
        self._buf.set_res(0, memoryview(self.states))

    def run(self) -> np.ndarray:
        self._eval()
        if self._buf.ret() != 0:
            raise RuntimeError(f"truth_flight_step map failed (return code {self._buf.ret()})")
        return self.states
