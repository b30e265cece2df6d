"""`edgempc sweep` flown for real: the paper's two tables, their figures, each cell's summary.
Its checks are medians of the inter-command interval (2 %), which a busy host does not move:
it runs beside other tests, not in the timing tier."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.closed_loop_util import write_mission

pytestmark = [pytest.mark.realtime]


@pytest.fixture
def mission(tmp_path):
    """The latency tests' short circle (2 s of trajectory)."""
    return write_mission(
        tmp_path / "short.toml", name="short", kind="circle", duration_s=2.0, takeoff_s=2.0,
        hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


def test_sweep_prints_both_tables(tmp_path, mission):
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "edgempc.cli", "sweep", "--mission", mission, "--seconds", "1"]
    cmd += ["--horizons", "20,40", "--rates", "40,100", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (
        "Table I: horizons at 40 Hz" in proc.stdout and "Table II: rates at N = 20" in proc.stdout
    )
    assert "cells" in proc.stderr  # the progress bar
    # Three cells: N=20 at 40 Hz serves both tables.
    assert sorted(p.name for p in out.glob("N*")) == ["N20_100hz", "N20_40hz", "N40_40hz"]
    for png in ("horizons_distribution.png", "rates_distribution.png"):
        assert (out / png).stat().st_size > 10_000
    table2 = proc.stdout.split("Table II")[1]
    median_row = next(line for line in table2.splitlines() if line.startswith("| median |"))
    ours_100 = float(median_row.split("|")[3].split("/")[0])
    assert ours_100 == pytest.approx(10.0, rel=0.02)
    # Each cell's interval is its period (the cells' summaries, beside the table).
    for cell, period_ms in (("N20_40hz", 25.0), ("N40_40hz", 25.0), ("N20_100hz", 10.0)):
        s = json.loads((out / cell / "summary.json").read_text())
        assert s["latency_ms"]["inter_command"]["median"] == pytest.approx(period_ms, rel=0.02)
