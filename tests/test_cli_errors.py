"""What a user can get wrong is one line on stderr and exit 2, never a traceback, and it fails
before any process starts or any file of a run is written (so these tests are quick)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runlog.writer import McapLog

pytestmark = pytest.mark.realtime

PY = [sys.executable, "-m", "edgempc.cli"]
# The tests run in a scratch folder (short, relative names in the messages): the package from here.
ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}


def _run(*argv, cwd):
    return subprocess.run(
        [*PY, *argv], capture_output=True, text=True, timeout=60, cwd=cwd, env=ENV
    )


def _one_line_error(proc, *needles):
    err = proc.stderr
    assert proc.returncode == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, err


def _files(tmp):
    d = tmp / "a_dir"
    d.mkdir()
    (tmp / "latin1.toml").write_bytes("rate_hz = 50.0  # caf\xe9\n".encode("latin-1"))
    (tmp / "empty.toml").write_text("# nothing but a comment\n")
    (tmp / "k.toml").write_text("[model]\nk_roll = -1.0\n")
    (tmp / "wind.toml").write_text("[wind]\nmean_ned = [nan, 0.0, 0.0]\n")
    (tmp / "rate.toml").write_text("[params]\nphysics_rate_hz = 1e9\n")
    (tmp / "low_fence.toml").write_text("geofence_max_alt_m = 0.9\n")
    key = tmp / "zero.key"
    key.write_bytes(bytes(32))
    os.chmod(key, 0o600)
    foreign = tmp / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")


CASES = [
    (["fly", "--controller-config", "a_dir"], ["a_dir: is a directory"]),
    (["fly", "--controller-config", "latin1.toml"], ["latin1.toml: not UTF-8"]),
    (["fly", "--controller-config", "missing.toml"], ["missing.toml: file not found"]),
    (["fly", "--controller-config", "empty.toml"], ["empty.toml: empty", "delete it or give"]),
    (["fly", "--controller-config", "k.toml"], ["k.toml: [model] k_roll must be in [0.1, 10.0]"]),
    (["fly", "--vehicle-config", "wind.toml"], ["wind.toml: wind.mean_ned[0] must be a finite"]),
    (["fly", "--vehicle-config", "rate.toml"], ["physics_rate_hz must be in [200.0, 2000.0] Hz"]),
    (["fly", "--duration", "-1"], ["--duration", "(0, 3600] s, got -1.0"]),
    (["fly", "--duration", "nan"], ["--duration", "got nan"]),
    (["fly", "--vehicles", "0"], ["--vehicles must be in [1, 64], got 0"]),
    (["fly", "--lockstep-d2-ms", "-5"], ["--lockstep-d2-ms", ">= 0, got -5.0"]),
    (["fly", "--lockstep", "--lockstep-d2-ms", "25"], ["lockstep d2 must be in [0, 20) ms"]),
    (["fly", "--port", "70000"], ["port must be in [0, 65535], got 70000"]),
    (["fly", "--uplink-loss", "1.5"], ["loss must be in [0.0, 1.0], got 1.5"]),
    (["fly", "--horizon", "5"], ["horizon must be an int in [20, 100], got 5"]),
    (["fly", "--signing-key", "zero.key"], ["zero.key: signing key is 32 times the byte 0x00"]),
    (["fly", "--signing-key", "a_dir"], ["a_dir: is a directory, not a signing key file"]),
    (["fly", "--signing-key", "nokey"], ["nokey: signing key file not found"]),
    (
        ["fly", "--mission", "waypoints", "--failsafe-config", "low_fence.toml"],
        ["mission waypoints leaves the geofence at t=", "ceiling 0.9 m", "low_fence.toml"],
    ),
    (["fly", "--out", "/proc/edgempc_x"], ["--out /proc/edgempc_x: cannot write there"]),
    (["fly", "--out", "foreign"], ["--out foreign: not empty and not a run folder", "--force"]),
    (["edge", "--out", "/proc/edgempc_x"], ["--out /proc/edgempc_x: cannot write there"]),
    (["vehicle", "--out", "/proc/edgempc_x"], ["--out /proc/edgempc_x: cannot write there"]),
    (["edge", "--settings", "missing.json"], ["missing.json: file not found"]),
    (["edge", "--settings", "latin1.toml"], ["latin1.toml: not a settings.json of edgempc"]),
    (["vehicle", "--settings", "empty.toml", "--seed", "3"], ["holds every setting", "--seed"]),
    (["edge", "--cpu", "4096"], ["--cpu 4096: not a CPU this process may run on ("]),
]


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    t = tmp_path_factory.mktemp("cli")
    _files(t)
    return t


@pytest.mark.parametrize(("argv", "needles"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_user_errors_are_one_line(tmp, argv, needles):
    _one_line_error(_run(*argv, cwd=tmp), *needles)
    assert (tmp / "foreign").is_dir() and not (tmp / "foreign" / "vehicle.log").exists()


def _log(path, n=400):
    log = McapLog(path, metadata={"run": {"lockstep": "false"}}, chunk_size=1024)
    for i in range(n):
        log.log("/t", {"i": i, "x": np.arange(3) * i}, publish_time_ns=i)
    log.close()
    return path.read_bytes()


def test_damaged_logs_given_to_report_and_replay_are_one_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    data = _log(run / "vehicle.mcap")
    flipped = bytearray(data)
    # One bit inside the second compressed chunk (after a zstd frame's magic): its CRC or
    # its decompression fails.
    second = data.index(b"\x28\xb5\x2f\xfd", data.index(b"\x28\xb5\x2f\xfd") + 4)
    flipped[second + 30] ^= 0x10
    (run / "edge.mcap").write_bytes(bytes(flipped))
    for argv in (["report", str(run)], ["replay", str(run), "--resolve"]):
        _one_line_error(_run(*argv, cwd=tmp_path), "edge.mcap: corrupt MCAP near byte")
    (run / "edge.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(40))
    _one_line_error(_run("report", str(run), cwd=tmp_path), "edge.mcap")
