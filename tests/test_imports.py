"""Import rules, read from the source (AST, function-level imports included): which package may
use which, and no import cycles between modules."""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = (
    "edgempc", "edge_controller", "vehicle_sim", "failsafe", "mavlink_bridge", "configs",
    "runlog", "geometry",
)  # fmt: skip


@cache
def modules() -> dict[str, Path]:
    """Every module of the packages by dotted name (a package by its __init__)."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _imported_names(name: str, path: Path) -> set[str]:
    """Dotted names `name` imports anywhere in the file; `from x import y` gives x.y and x."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


@cache
def imports() -> dict[str, frozenset[str]]:
    """Module -> the names it imports (all of them, third-party included)."""
    return {m: frozenset(_imported_names(m, p)) for m, p in modules().items()}


@cache
def module_graph() -> dict[str, frozenset[str]]:
    """Module -> the project modules it imports (a package's __init__ is not an edge)."""
    mods = modules()
    return {
        m: frozenset(t for t in names if t in mods and t != m and mods[t].name != "__init__.py")
        for m, names in imports().items()
    }


def _top(name: str) -> str:
    return name.split(".")[0]


def _offenders(where: str, banned: set[str]) -> list[str]:
    return sorted(
        f"{m} imports {t}"
        for m, names in imports().items()
        if _top(m) == where or m == where
        for t in names
        if _top(t) in banned or t in banned
    )


def test_the_walk_sees_the_project():
    graph = module_graph()
    assert {"edgempc.cli", "edgempc.fly", "failsafe.monitor", "vehicle_sim.core"} <= set(graph)
    assert "edgempc.fleet" in graph["edgempc.cli"]  # a function-level import is seen
    assert "edgempc.run_settings" in graph["edgempc.fly"]


def test_the_failsafe_needs_nothing_of_the_edge_or_the_transport():
    assert _offenders("failsafe", {"mavlink_bridge", "edge_controller"}) == []


def test_the_edge_controller_and_the_vehicle_sim_never_import_each_other():
    assert _offenders("edge_controller", {"vehicle_sim"}) == []
    assert _offenders("vehicle_sim", {"edge_controller"}) == []


def test_only_the_bridge_imports_pymavlink():
    found = [
        f"{m} imports {t}"
        for m, names in imports().items()
        if _top(m) != "mavlink_bridge"
        for t in names
        if _top(t) == "pymavlink"
    ]
    assert found == []


@pytest.mark.parametrize("module", ["edgempc.fly", "edgempc.fleet"])
def test_fly_and_fleet_do_not_import_the_command_line(module):
    assert "edgempc.cli" not in imports()[module]


def cycles(graph: dict[str, frozenset[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": frozenset({"b"}), "b": frozenset({"c"}), "c": frozenset({"a"}), "d": frozenset()}
    assert cycles(graph) == [frozenset({"a", "b", "c"})]


def test_no_import_cycles_between_modules():
    found = set(cycles(module_graph()))
    assert found == set(), [sorted(c) for c in found]
