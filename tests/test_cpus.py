"""Which CPU fly's processes run on (edgempc/cpus.py)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading

import pytest

from configs.loader import ConfigError
from edgempc import cpus
from edgempc.child_argv import settings_child
from edgempc.cli import _parser as build_parser


def test_pinned_puts_the_edge_on_the_last_cpu_and_the_vehicle_on_the_first(monkeypatch):
    monkeypatch.setattr(cpus, "allowed", lambda: [0, 1, 2, 3])
    assert cpus.pair("pinned") == (3, 0)
    assert cpus.pair("shared") == (None, None)
    monkeypatch.setattr(cpus, "allowed", lambda: [2])  # one CPU: nothing to pin apart
    assert cpus.pair("pinned") == (None, None)


def test_pin_takes_an_allowed_cpu_and_names_the_allowed_ones_otherwise():
    before = os.sched_getaffinity(0)
    try:
        first = cpus.allowed()[0]
        cpus.pin(first)
        assert os.sched_getaffinity(0) == {first}
        with pytest.raises(ConfigError, match=r"--cpu 4096: not a CPU this process may run on"):
            cpus.pin(4096)
        cpus.pin(None)  # as is
        assert os.sched_getaffinity(0) == {first}
    finally:
        os.sched_setaffinity(0, before)


def test_pin_moves_the_threads_already_running_too():
    """A thread started before the pin (as a native library's workers start at import) runs
    on the pinned CPU as well, not wherever it liked."""
    started, done = threading.Event(), threading.Event()
    tid: list[int] = []

    def worker():
        tid.append(threading.get_native_id())
        started.set()
        done.wait(10)

    before = {t: os.sched_getaffinity(t) for t in cpus._threads()}
    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    started.wait(10)
    try:
        first = cpus.allowed()[0]
        cpus.pin(first)
        assert os.sched_getaffinity(tid[0]) == {first}
        assert os.sched_getaffinity(0) == {first}
    finally:
        done.set()
        thread.join(10)
        for t, cpu_set in before.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(t, cpu_set)


@pytest.mark.realtime
def test_one_blas_thread_unless_the_environment_says_otherwise():
    """edgempc sets it before numpy is imported (edgempc/__init__.py): a numpy with OpenBLAS
    then starts no worker thread to spin beside the loop."""
    code = (
        "import os, edgempc, numpy; "
        "print(os.environ['OPENBLAS_NUM_THREADS'], len(os.listdir('/proc/self/task')))"
    )
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = _output([sys.executable, "-c", code], env=env)
    assert out.split() == ["1", "1"]
    out = _output([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"})
    assert out.split()[0] == "2"


def _output(argv: list[str], env: dict[str, str]) -> str:
    return subprocess.run(argv, env=env, capture_output=True, text=True, check=True).stdout


def test_the_children_command_lines_carry_the_cpu_and_parse(tmp_path):
    argv = settings_child("edge", tmp_path / "s.json", "udpin:127.0.0.1:1", tmp_path, cpu=1)
    args = build_parser().parse_args(argv[3:])
    assert args.cpu == 1
    argv = settings_child("vehicle", tmp_path / "s.json", "udpout:127.0.0.1:1", tmp_path)
    assert "--cpu" not in argv and build_parser().parse_args(argv[3:]).cpu is None
    assert build_parser().parse_args(["fly"]).cpus == "pinned"
