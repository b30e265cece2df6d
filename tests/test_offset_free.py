"""Offset-free tracking of vehicles that are not the model, flown in lockstep in one process
(edgempc.inprocess: no socket, no child process): a wrong hover thrust, drag, wind, a sagging
battery, a slower attitude response; the disturbance estimate against the truth; replay with
the disturbance states; and the disturbance model off is the paper's formulation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from configs.loader import ConfigError
from edgempc.inprocess import fly_in_process
from edgempc.replay import edge_log
from edgempc.replay import resolve as replay_resolve
from edgempc.report import tracking, write_report
from edgempc.run_settings import resolve
from edgempc.settings_io import vehicle_config
from runlog.reader import read_log
from tests.closed_loop_util import write_mission


@dataclasses.dataclass
class Flight:
    out: Path
    track: dict
    series: dict
    commands: list[dict]
    truth: list[dict]


def fly(out: Path, mission: str, vehicle: str | None = None, **kw) -> Flight:
    settings = resolve(lockstep=True, mission=mission, seed=5, vehicle_file=vehicle, **kw)
    flight = fly_in_process(settings, out, progress=lambda _line: None)
    assert flight.code == 0 and flight.result.completed, flight.result.reason
    vehicle_log, edge = read_log(out / "vehicle.mcap"), read_log(out / "edge.mcap")
    track, series = tracking(vehicle_log, edge)
    return Flight(
        out, track, series, edge.topic("/edge/command"), vehicle_log.topic("/vehicle/truth")
    )


def vehicle_file(path: Path, hover_thrust: float, **params) -> str:
    lines = ["[params]", f"hover_thrust = {hover_thrust}"]
    lines += [f"{k} = {v}" for k, v in params.items()]
    lines += ["[hold]", "hover_thrust = 0.5"]  # the vehicle's own belief starts at the default
    path.write_text("\n".join(lines) + "\n")
    return str(path)


@pytest.fixture(scope="module")
def tmp(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("offset_free")


@pytest.fixture(scope="module")
def circle(tmp) -> str:
    return write_mission(tmp / "circle.toml", name="c40", kind="circle", duration_s=40.0,
                         radius_m=1.5, period_s=20.0, ramp_s=2.0)  # fmt: skip


@pytest.fixture(scope="module")
def lap(tmp) -> str:
    return write_mission(tmp / "lap.toml", name="lap", kind="circle", duration_s=20.0,
                         radius_m=1.5, period_s=20.0, ramp_s=2.0)  # fmt: skip


@pytest.fixture(scope="module")
def windy_mismatched(tmp, circle) -> Flight:
    return fly(tmp / "mw", circle, "mismatched_windy")


@pytest.mark.parametrize("hover_thrust", [0.56, 0.44])
def test_a_wrong_hover_thrust_leaves_no_height_offset_in_hover(tmp, hover_thrust):
    """The edge assumes 0.5. Within 5 s of take-off and after, the height error is <= 5 mm,
    and the estimate is the truth."""
    mission = write_mission(tmp / "hover.toml", name="hover", kind="hover", duration_s=8.0)
    veh = vehicle_file(tmp / f"h{hover_thrust}.toml", hover_thrust)
    f = fly(tmp / f"hover{hover_thrust}", mission, veh)
    t = f.series["t_mission_s"]
    ez = f.series["pos_m"][:, 2] - f.series["ref_m"][:, 2]
    after = (t >= 5.0) & (t <= 15.0)  # take-off 4 s, hover 3 s, 8 s of hover "trajectory"
    assert after.sum() > 900
    assert np.abs(ez[after]).max() <= 0.005
    est = [c["hover_thrust_est"] for c in f.commands if 5.0 <= c["t_mission_s"] <= 15.0]
    assert np.abs(np.array(est) - hover_thrust).max() <= 0.01 * hover_thrust
    # The vehicle's own hold would fly with its own estimate, learnt in flight from 0.5.
    belief = [m["hover_thrust_belief"] for m in f.truth if m["t_vehicle_s"] > 8.0]
    assert belief and abs(belief[-1] - hover_thrust) <= 0.01


def test_a_heavy_vehicle_tracks_the_circle(tmp, lap):
    f = fly(tmp / "heavy", lap, vehicle_file(tmp / "heavy.toml", 0.56))
    assert f.track["rms_m"] <= 0.01, f.track


def test_mismatched_and_windy_tracks_the_circle(windy_mismatched):
    assert windy_mismatched.track["rms_m"] <= 0.03, windy_mismatched.track
    assert windy_mismatched.track["max_m"] <= 0.08, windy_mismatched.track


def test_mismatched_and_windy_with_delay_and_noise(tmp, lap):
    delay = {"delay_ms": 50.0}
    f = fly(tmp / "mwd", lap, "mismatched_windy", uplink=delay, downlink=delay,
            sensor_noise=True)  # fmt: skip
    assert f.track["rms_m"] <= 0.04, f.track


def test_without_the_disturbance_model_the_offset_stays(tmp, lap):
    """Off is the paper's formulation: no integral action, so the mismatch is an offset (the
    same vehicle as the test above), and no disturbance is logged."""
    f = fly(tmp / "off", lap, "mismatched_windy", disturbance_model=False)
    assert f.track["rms_xyz_m"][2] > 0.05, f.track
    assert "d" not in f.commands[0] and "hover_thrust_est" not in f.commands[0]


def test_the_estimate_follows_a_sagging_battery(tmp):
    mission = write_mission(tmp / "long.toml", name="long", kind="circle", duration_s=30.0,
                            radius_m=1.5, period_s=20.0, ramp_s=2.0)  # fmt: skip
    f = fly(tmp / "sag", mission, "sagging")
    t_truth = np.array([m["t_vehicle_s"] for m in f.truth])
    h_truth = np.array([m["hover_thrust"] for m in f.truth])
    assert h_truth[-1] >= 1.04 * h_truth[0]  # it did sag (+0.1 % per second)
    flying = [c for c in f.commands if c["t_mission_s"] >= 3.0]
    t_cmd = np.array([c["time_boot_ms"] / 1000.0 for c in flying])
    est = np.array([c["hover_thrust_est"] for c in flying])
    truth = np.interp(t_cmd, t_truth, h_truth)
    assert np.abs(est / truth - 1.0).max() <= 0.02
    # The report says so, and draws the estimate against the truth.
    summary = write_report(f.out)
    assert summary["hover_thrust"]["max_error_pct"] <= 2.0
    assert summary["hover_thrust"]["true_final"] == pytest.approx(h_truth[-1])
    assert (f.out / "hover_thrust.png").stat().st_size > 10_000


def test_the_twin_is_not_worse(tmp, lap):
    f = fly(tmp / "twin", lap, "twin")
    assert f.track["rms_m"] <= 0.003, f.track
    d = np.array([c["d"] for c in f.commands if c["t_mission_s"] > 2.0])
    assert np.abs(d[:, 0] - 1.0).max() <= 0.01 and np.abs(d[:, 1:]).max() <= 0.05


def test_a_slower_attitude_response_stays_within_the_core_bounds(tmp, lap):
    """Not estimated (the disturbance model has no attitude states): 30 % slower than the
    model, the loop stays stable and within the core bounds."""
    veh = tmp / "slow.toml"
    veh.write_text(f"[params]\ntau_att_s = {0.114 * 1.3}\n")
    f = fly(tmp / "slow", lap, str(veh))
    assert f.track["max_m"] <= 0.25 and f.track["rms_m"] <= 0.10, f.track


def test_replay_resolves_the_commands_exactly_with_the_disturbance_states(windy_mismatched):
    out = replay_resolve(edge_log(windy_mismatched.out))
    assert out["same_config"] and out["commands"] > 2000
    assert max(out["max_abs"].values()) == 0.0, out["max_abs"]


def test_compiled_physics_models_the_mismatched_vehicle(tmp):
    """Battery sag and an attitude gain are modelled by the compiled periods as by the Python
    steps: the same flight to rounding."""
    mission = write_mission(
        tmp / "short.toml", name="short", kind="circle", duration_s=6.0, takeoff_s=2.0,
        hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    veh = vehicle_file(tmp / "odd.toml", 0.52, attitude_gain=0.9, hover_thrust_drift_per_s=0.002)
    a = fly(tmp / "odd_c", mission, veh)
    b = fly(tmp / "odd_py", mission, veh, lockstep_physics="python")
    assert len(a.truth) == len(b.truth) > 900
    worst = max(
        np.abs(np.subtract(x["pos_ned_m"], y["pos_ned_m"])).max()
        for x, y in zip(a.truth, b.truth, strict=True)
    )
    assert worst <= 1e-9
    assert a.track["rms_m"] <= 0.01, a.track


def test_a_preset_is_named_and_a_wrong_name_is_an_error():
    assert vehicle_config("mismatched").params.hover_thrust == 0.56
    assert vehicle_config("windy").wind.mean_ned == (2.0, 1.0, 0.0)
    with pytest.raises(ConfigError, match="no such file or preset .*mismatched.*twin"):
        vehicle_config("mismatchd")
