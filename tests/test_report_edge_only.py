"""`edgempc report` on a folder with the edge's log alone (the edge flew a vehicle that logs
nothing of ours): every table and figure that log allows, the list of what needs the vehicle's,
exit 0; and `edgempc edge`'s own summary.json. A lockstep flight in one process makes the logs
(fast tier: no socket, no child process)."""

from __future__ import annotations

import json
import math

import pytest

from edgempc.cli import main
from edgempc.inprocess import fly_in_process
from edgempc.report import summarise, write_report
from edgempc.run_settings import resolve
from tests.closed_loop_util import write_mission


@pytest.fixture(scope="module")
def edge_only(tmp_path_factory):
    mission = write_mission(
        tmp_path_factory.mktemp("m") / "m.toml", name="eo", kind="circle", duration_s=3.0,
        takeoff_s=2.0, hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    out = tmp_path_factory.mktemp("run")
    flight = fly_in_process(resolve(lockstep=True, mission=mission, seed=5), out)
    assert flight.code == 0, flight.result.reason
    full, _ = summarise(out)  # with both logs, for comparison
    (out / "vehicle.mcap").unlink()
    return out, full


def test_report_on_the_edge_log_alone_writes_what_it_can_and_names_the_rest(edge_only, capsys):
    out, full = edge_only
    assert main(["report", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vehicle_log"] is False and summary["completed"] is True
    assert any("L_total" in s for s in summary["needs_vehicle_log"])
    # The true error is unknown; the estimate's error is there and close to the true one
    # (noise off: the estimate is the measured state, predicted forward).
    assert summary["tracking"]["rms_m"] is None  # NaN -> null
    est = summary["tracking_estimated"]
    assert 0 < est["rms_m"] < 0.15
    assert est["rms_m"] == pytest.approx(full["tracking"]["rms_m"], abs=0.05)
    lat = summary["latency_ms"]
    assert lat["d2"]["n"] == lat["solve"]["n"] == summary["commands"] > 100
    assert lat["L_total"]["n"] == 0 and lat["d_down"]["n"] == 0
    # Lockstep: d1 was simulated and wall-clock send intervals say nothing (left empty, as the
    # two-log report leaves d1); d2 and solve were measured on the edge's clock.
    assert summary["lockstep"] and lat["d1"]["n"] == 0 and lat["inter_command"]["n"] == 0
    assert 0 < lat["solve"]["median"] <= lat["d2"]["median"]
    for name in ("report.md", "latency_per_step.png", "latency_distribution.png",
                 "trajectory_3d.png", "axes_and_error.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    md = (out / "report.md").read_text()
    assert "cannot show" in md and "edge's estimate" in md


def test_summary_of_the_edge_log_alone_has_the_contract_keys(edge_only):
    out, _ = edge_only
    summary = write_report(out)
    for key in ("mission", "completed", "horizon", "rate_hz", "duration_s", "tracking", "solve_ms"):
        assert key in summary
    assert math.isfinite(summary["solve_ms"]["p99"]) and summary["duration_s"] > 2.5
