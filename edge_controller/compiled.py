"""CasADi functions of the control path compiled to C once, kept in a cache, loaded from there.

The generated C does the operations of CasADi's virtual machine in the same order; compiled
without -ffast-math and without contracting a*b+c into a fused multiply-add, it gives the same
numbers bit for bit (tests/test_compiled.py checks it), several times faster (`python -m
bench.micro`, rows vm/compiled). So whether a function is compiled changes the time of a step,
never its result: without a C compiler, with the cache unwritable, or with
EDGEMPC_COMPILED_CACHE=off, `compiled` returns the function as built.

The cache is keyed by the generated code and the flags: a changed model, horizon or CasADi
version is a new file. The first run of a problem compiles it (seconds, at start-up, before any
flight), later ones load it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi

CACHE_ENV = "EDGEMPC_COMPILED_CACHE"  # a directory, or "off"
DEFAULT_CACHE = Path.home() / ".cache" / "edgempc" / "compiled"
# Same numbers as the virtual machine: no fast-math, no fused multiply-add. Only the functions
# are exported: two libraries' helpers of one name (fns_copy, ...) never bind to each other.
EXACT_FLAGS = (
    "-fno-fast-math",
    "-ffp-contract=off",
    "-shared",
    "-fPIC",
    "-fvisibility=hidden",
    '-DCASADI_SYMBOL_EXPORT=__attribute__((visibility("default")))',
)
# gcc -O1 on the horizon's unrolled Riccati pass (about a megabyte of C at N = 20) takes a
# quarter of a minute; -O0 a tenth of that and still most of the gain.
LARGE_C_CHARS = 300_000
COMPILE_TIMEOUT_S = 120.0


def cache_dir() -> Path | None:
    """Where compiled functions are kept; None when compiling is off."""
    env = os.environ.get(CACHE_ENV, "")
    if env.lower() == "off":
        return None
    return Path(env) if env else DEFAULT_CACHE


# This process's: (the functions given, kept alive so their ids stay theirs, the answer).
_LOADED: dict[tuple, tuple[tuple, list]] = {}


def compiled(*fns: casadi.Function) -> list[casadi.Function]:
    """`fns` compiled (into one library: one compiler run), or as given if they cannot be.
    The same function objects again (a fleet's K vehicles share theirs): the same answer."""
    where, compiler = cache_dir(), shutil.which("gcc") or shutil.which("cc")
    if where is None:
        return list(fns)
    if compiler is None:
        _say_once("no C compiler (gcc, cc) on PATH")
        return list(fns)
    memo_key = (str(where), *map(id, fns))
    if memo_key in _LOADED:
        return list(_LOADED[memo_key][1])
    out = _load(where, compiler, fns)
    _LOADED[memo_key] = (fns, out)
    return list(out)


def _load(where: Path, compiler: str, fns: tuple) -> list[casadi.Function]:
    cg = casadi.CodeGenerator("fns.c", {"with_header": False})
    for fn in fns:
        cg.add(fn)
    code = cg.dump()
    flags = ("-O0" if len(code) > LARGE_C_CHARS else "-O1", *EXACT_FLAGS)
    key = hashlib.sha256("\n".join((casadi.__version__, *flags, code)).encode()).hexdigest()
    lib = where / f"{fns[0].name()}-{key[:24]}.so"
    try:
        if not lib.exists():
            _compile(compiler, flags, code, lib)
        return [casadi.external(fn.name(), str(lib)) for fn in fns]
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        _say_once(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        return list(fns)  # the same numbers, only slower


_said: list[str] = []


def _say_once(why: str) -> None:
    """One line, once per process: the control path runs on CasADi's virtual machine (the
    same numbers, several times slower)."""
    if not _said:
        _said.append(why)
        warnings.warn(
            f"edgempc: CasADi functions not compiled ({why}); {CACHE_ENV}=off silences this",
            RuntimeWarning,
            stacklevel=3,
        )


def _compile(compiler: str, flags: tuple[str, ...], code: str, lib: Path) -> None:
    """Compile into a file of its own, then move it in place: processes compiling the same
    function at once each leave a whole library, never a half-written one."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        src, out = Path(tmp) / "fn.c", Path(tmp) / "fn.so"
        src.write_text(code)
        subprocess.run(
            [compiler, *flags, str(src), "-o", str(out), "-lm"],
            check=True,
            capture_output=True,
            timeout=COMPILE_TIMEOUT_S,
        )
        os.replace(out, lib)
