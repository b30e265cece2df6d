"""Which CPU fly's processes run on (edgempc/cpus.py)."""

from __future__ import annotations

import os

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


def test_the_children_command_lines_carry_the_cpu_and_parse(tmp_path):
    argv = settings_child("edge", tmp_path / "s.json", "udpin:127.0.0.1:1", tmp_path, cpu=1)
    args = build_parser().parse_args(argv[3:])
    assert args.cpu == 1
    argv = settings_child("vehicle", tmp_path / "s.json", "udpout:127.0.0.1:1", tmp_path)
    assert "--cpu" not in argv and build_parser().parse_args(argv[3:]).cpu is None
    assert build_parser().parse_args(["fly"]).cpus == "pinned"
