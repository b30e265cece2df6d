"""bench.mpc: the closed loop on the truth plant tracks the circle; the plants agree at rest."""

from __future__ import annotations

import json

import numpy as np

from bench.mpc import Rk4Plant, TruthPlant, main
from edge_controller.model import ModelParams


def test_quick_run_tracks_circle(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    assert main(["--quick", "--no-baseline", "--seconds", "2", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["horizon"] for r in rows] == [20, 100]
    for r in rows:
        assert r["failures"] == 0 and r["fallbacks"] == 0
        assert r["max_err_m"] < 0.05
    assert "targets at N=100" in capsys.readouterr().out


def test_truth_plant_round_trips_state_and_hovers() -> None:
    x0 = np.array([1.0, -2.0, 1.5, 0.3, -0.2, 0.1, 0.05, -0.04])
    truth = TruthPlant()
    truth.reset(x0)
    np.testing.assert_allclose(truth.state(), x0, atol=1e-12)
    hover = np.r_[0.0, 0.0, 1.0, np.zeros(5)]
    u = ModelParams().hover_input()
    for plant in (truth, Rk4Plant()):
        plant.reset(hover)
        plant.advance(u, 1.0)
        np.testing.assert_allclose(plant.state(), hover, atol=1e-9)
