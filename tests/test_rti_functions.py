"""One set of compiled RTI functions per problem, shared by its solvers (a fleet's vehicles):
each solver's numbers stay its own."""

from __future__ import annotations

import dataclasses

import numpy as np

from edge_controller.missions import Mission, load_mission
from edge_controller.model import ModelParams
from edge_controller.mpc_problem import MpcSettings
from edge_controller.rti_functions import rti_functions
from edge_controller.rti_hpipm import RtiHpipm

MODEL = ModelParams()
U_HOVER = MODEL.hover_input()
CIRCLE = Mission(load_mission("circle"), np.zeros(3))


def test_the_functions_are_built_once_per_problem() -> None:
    s = MpcSettings(horizon=20)
    same = dataclasses.replace(s, deadline_s=0.01, control_period_s=0.02, sqp_iterations=2)
    assert rti_functions(MODEL, s, False) is rti_functions(MODEL, same, False)
    assert rti_functions(MODEL, s, False) is not rti_functions(MODEL, s, True)
    other = dataclasses.replace(s, max_tilt_rad=0.4)
    assert rti_functions(MODEL, s, False) is not rti_functions(MODEL, other, False)


def _problems(k: int, n: int):
    rng = np.random.default_rng(k)
    x_ref = CIRCLE.state_reference(20.0 + k + 0.05 * np.arange(1, n + 1))
    x0 = x_ref[0] + np.r_[0.3 * rng.normal(size=3), np.zeros(5)]
    if k % 2:
        x_ref[:, 0] += 3.0  # a bound active: HPIPM's answer
    return x0, x_ref, np.tile(x0, (n + 1, 1)), np.tile(U_HOVER, (n, 1))


def test_solvers_sharing_functions_interleaved_answer_as_alone() -> None:
    """Three solvers of one problem, prepared and solved interleaved (prepare all, then solve
    all), against one fresh solver per problem: bit for bit, law and HPIPM alike."""
    n = 20
    s = MpcSettings(horizon=n)
    problems = [_problems(k, n) for k in range(3)]
    shared = [RtiHpipm(MODEL, s) for _ in problems]
    for rti, (_x0, x_ref, xg, ug) in zip(shared, problems, strict=True):
        rti.prepare(U_HOVER, x_ref, xg, ug)
    together = [
        rti.solve(x0, x_ref, U_HOVER, xg, ug)
        for rti, (x0, x_ref, xg, ug) in zip(shared, problems, strict=True)
    ]
    statuses = set()
    for out, (x0, x_ref, xg, ug) in zip(together, problems, strict=True):
        alone = RtiHpipm(MODEL, s).solve(x0, x_ref, U_HOVER, xg, ug)
        np.testing.assert_array_equal(out.u_plan, alone.u_plan)
        np.testing.assert_array_equal(out.x_plan, alone.x_plan)
        statuses.add(out.status == "riccati")
    assert statuses == {True, False}  # both ways were exercised
    assert all(rti.prepared_used == 1 for rti in shared)
