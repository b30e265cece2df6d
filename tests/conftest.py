"""The two test tiers. A test that opens a socket, starts a process or waits on the wall clock
is marked `realtime`; the rest is the fast tier (`pytest -m "not realtime"`), and there a socket
or a child process is an error, so that a test cannot slip into the wrong tier unnoticed."""

from __future__ import annotations

import socket
import subprocess

import pytest

import edgempc  # noqa: F401  (first: one BLAS thread, as in the processes flown)
from edge_controller.compiled import CACHE_ENV


class _Refused:
    def __init__(self, what: str) -> None:
        self.what = what

    def __call__(self, *args, **kwargs):
        raise RuntimeError(f"a fast-tier test {self.what}: mark it @pytest.mark.realtime")


@pytest.fixture(autouse=True)
def _fast_tier_guard(request, monkeypatch):
    if request.node.get_closest_marker("realtime") is None:
        # No compiler runs: the control path on CasADi's virtual machine (the same numbers,
        # tests/test_compiled.py).
        monkeypatch.setenv(CACHE_ENV, "off")
        monkeypatch.setattr(socket, "socket", _Refused("opened a socket"))
        monkeypatch.setattr(subprocess, "Popen", _Refused("started a process"))
    yield
