"""The control path's compiled CasADi functions give the virtual machine's numbers bit for bit;
without a compiler or a usable cache the functions run as built, with one line said."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from edge_controller import compiled as comp
from edge_controller.missions import Mission, load_mission
from edge_controller.model import ModelParams
from edge_controller.mpc_problem import MpcSettings
from edge_controller.propagation import Propagator
from edge_controller.rti_hpipm import RtiHpipm

MODEL = ModelParams()
PSD = (0.5, 0.05, (2e-3, 0.05, 0.05))


def _rti_steps(rti: RtiHpipm, steps: int = 6) -> list[np.ndarray]:
    """A few RTI steps along a circle from a state off it, each prepared (the law) and one
    with its tilt bound active (HPIPM): every plan."""
    n = rti.n
    circle = Mission(load_mission("circle"), np.zeros(3))
    u = MODEL.hover_input()
    p = np.r_[1.02, 0.1, -0.05, 9.81 / 1.02, 0.0, 0.0]
    x0 = circle.state_reference(np.array([12.0]))[0] + np.r_[0.05, -0.03, 0.02, 0, 0, 0, 0, 0]
    xg, ug, out = np.tile(x0, (n + 1, 1)), np.tile(u, (n, 1)), []
    for k in range(steps):
        x_ref = circle.state_reference(12.0 + 0.05 * (k + np.arange(1, n + 1)))
        if k == steps - 1:
            x0 = x0 + np.r_[0, 1.5, 0, 0, 0, 0, 0, 0]  # far off: a tilt bound binds
        rti.prepare(u, x_ref, xg, ug, p)
        res = rti.solve(x0, x_ref, u, xg, ug, p)
        out += [res.x_plan, res.u_plan]
        xg = np.vstack([res.x_plan[1:], res.x_plan[-1:]])
        ug = np.vstack([res.u_plan[1:], res.u_plan[-1:]])
        x0, u = res.x_plan[1], res.u_plan[0]
    assert 0 < rti.riccati_used < rti.iterations * steps  # the law and HPIPM both answered
    return out


def _propagations(prop: Propagator) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    out = []
    for n in (1, 3, 7, 16, 37):
        prop.x[:] = rng.normal(size=prop.nx) * 0.3
        prop.u[:] = MODEL.hover_input() + rng.normal(size=3) * 0.2
        prop.h[0] = 0.004
        prop.phi[:], prop.qd[:] = np.eye(prop.nx), 0.0
        prop.advance(n, True)
        out += [prop.x.copy(), prop.phi.copy(), prop.qd.copy()]
        prop.advance(n, False)
        out.append(prop.x.copy())
    return out


@pytest.mark.realtime  # runs the C compiler
def test_compiled_functions_give_the_virtual_machines_numbers(tmp_path, monkeypatch):
    monkeypatch.setenv(comp.CACHE_ENV, "off")
    vm_rti = RtiHpipm(MODEL, MpcSettings(horizon=20), disturbance=True)
    vm_prop = Propagator(MODEL, *PSD)
    monkeypatch.setenv(comp.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(comp, "_said", [])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a function left to the virtual machine is said
        cc_rti = RtiHpipm(MODEL, MpcSettings(horizon=20), disturbance=True)
        cc_prop = Propagator(MODEL, *PSD)
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".so"] * 4  # rti x3, propagation
    want = _rti_steps(vm_rti)
    for a, b in zip(want, _rti_steps(cc_rti), strict=True):
        assert np.array_equal(a, b)
    for a, b in zip(_propagations(vm_prop), _propagations(cc_prop), strict=True):
        assert np.array_equal(a, b)
    # A second process's start: loaded from the cache, nothing compiled.
    comp._LOADED.clear()
    before = {p: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    again = RtiHpipm(MODEL, MpcSettings(horizon=20), disturbance=True)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == before
    for a, b in zip(want, _rti_steps(again), strict=True):
        assert np.array_equal(a, b)


def test_without_a_compiler_or_a_cache_the_functions_run_as_built(tmp_path, monkeypatch):
    f = Propagator(MODEL, *PSD)._bind_function(2, True)
    monkeypatch.setenv(comp.CACHE_ENV, "off")
    assert comp.compiled(f) == [f]
    monkeypatch.setattr(comp, "_said", [])
    monkeypatch.setenv(comp.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(comp.shutil, "which", lambda _name: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        assert comp.compiled(f) == [f]
    monkeypatch.undo()
    monkeypatch.setenv(comp.CACHE_ENV, str(tmp_path / "a_file"))
    (tmp_path / "a_file").write_text("not a directory")
    monkeypatch.setattr(comp, "_said", [])
    with pytest.warns(RuntimeWarning, match="not compiled"):
        assert comp.compiled(f) == [f]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per process
        assert comp.compiled(f) == [f]
