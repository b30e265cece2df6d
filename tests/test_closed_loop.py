"""Closed loop: `edgempc fly` runs the real vehicle and edge processes over UDP on loopback."""

import json
import subprocess
import sys

import pytest

from runlog.reader import read_log

pytestmark = pytest.mark.realtime


def fly(tmp_path, *args, timeout=180):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "summary.json").read_text()), proc


def test_short_circle_tracks_within_bounds(tmp_path):
    out, s, proc = fly(
        tmp_path, "--mission", "circle", "--duration", "8", "--horizon", "40", "--rate", "50"
    )
    assert s["completed"] is True, s["reason"]
    assert s["mission"] == "circle" and s["horizon"] == 40 and s["rate_hz"] == 50.0
    assert s["duration_s"] == pytest.approx(8.0, abs=0.05)
    assert s["tracking"]["max_m"] <= 0.25 and s["tracking"]["rms_m"] <= 0.10
    assert s["solve_ms"]["failures"] == 0
    # The vehicle flew edge commands all the way: no failsafe hold on a clean link.
    assert not any(t["to"] == "HOLD" for t in s["failsafe"]["transitions"])
    # Nothing refused but, on a starved machine, the odd command too old to fly (stale), and
    # plans the vehicle's clock cannot place (its sim time slipped behind the wall clock that
    # the edge's clock sync maps to it).
    timing = {"stale", "plan_stale", "plan_future_stamp"}
    assert set(s["refused"]) <= timing and s["refused"].get("stale", 0) <= 0.01 * s["commands"]
    assert f"report: {out / 'report.md'}" in proc.stdout
    for name in (
        "report.md",
        "trajectory_3d.png",
        "axes_and_error.png",
        "vehicle.mcap",
        "edge.mcap",
    ):
        assert (out / name).stat().st_size > 0, name
    # Both sides' logs: the vehicle applied what the edge sent, and ended landed and disarmed.
    vehicle, edge = read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")
    sent = len(edge.topic("/edge/command"))
    applied = len(vehicle.topic("/vehicle/command"))
    assert sent > 0.9 * 50 * 20 and applied >= 0.99 * sent
    assert vehicle.topic("/vehicle/truth")[-1]["landed"] is True
    assert "versions" in edge.metadata and "controller_config" in edge.metadata
