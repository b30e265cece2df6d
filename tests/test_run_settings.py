"""The run settings: resolved once in the parent, written into the run folder, flown by the
children from that file (and resolved from the flags alike when a child is started by hand)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from configs.loader import ConfigError, to_dict
from edgempc.cli import _parser
from edgempc.run_settings import (
    LockstepSettings,
    RunSettings,
    from_args,
    read_settings,
    resolve,
    settings_of,
    settings_text,
    write_settings,
)
from runlog.reader import read_log
from tests.closed_loop_util import write_mission


def _unusual() -> RunSettings:
    """Settings off every default, so a field lost on the way shows."""
    return resolve(
        mission="waypoints",
        horizon=30,
        rate_hz=40.0,
        solver="opti_ipopt",
        compensation=False,
        uplink={"delay_ms": 7.5, "loss": 0.1},
        blackouts=["3:1", "9:0.5"],
        spikes=["4:1:20"],
        seed=12,
        sensor_noise=True,
        bus=True,
        vehicle_id="uav7",
        signing_key="some.key",
        duration_cut_s=4.5,
        lockstep=True,
        lockstep_d2_ms=3.25,
        lockstep_physics="python",
    )


def test_resolve_write_read_gives_the_same_object(tmp_path):
    settings = _unusual()
    assert settings != resolve()  # the overrides took
    back = read_settings(write_settings(settings, tmp_path))
    assert back == settings
    assert back.lockstep == LockstepSettings(enabled=True, d2_ms=3.25, physics="python")
    assert back.link.blackouts_s == ((3.0, 1.0), (9.0, 0.5))
    assert back.vehicle.seed == back.link.seed == 12 and back.bus.enabled is True


def test_the_file_is_strict_json(tmp_path):
    def refuse(token: str) -> None:
        raise AssertionError(f"non-standard JSON token {token}")

    data = json.loads(settings_text(_unusual()), parse_constant=refuse)
    assert data == json.loads(json.dumps(to_dict(_unusual())))


def test_a_hand_started_child_resolves_its_flags_as_the_parent_does():
    argv = ["edge", "--horizon", "30", "--rate", "40", "--uplink-delay-ms", "7.5"]
    argv += ["--blackout", "3:1", "--seed", "12", "--lockstep", "--lockstep-d2-ms", "3.25"]
    child = settings_of(_parser().parse_args(argv))
    parent = from_args(_parser().parse_args(["fly", *argv[1:]]))
    assert child == parent
    assert child.lockstep.d2_ms == 3.25 and child.controller.mpc.horizon == 30


def test_defaults_have_one_owner():
    fly = from_args(_parser().parse_args(["fly"]))
    assert fly.lockstep == LockstepSettings() and fly.mission.name == "circle"
    # A hand-started lockstep vehicle steps at the control rate it is given.
    veh = from_args(_parser().parse_args(["vehicle", "--lockstep-rate", "25"]))
    assert veh.lockstep.enabled and veh.controller.rate_hz == 25.0


def test_settings_and_settings_flags_do_not_mix(tmp_path):
    path = write_settings(resolve(), tmp_path)
    args = _parser().parse_args(["vehicle", "--settings", str(path), "--seed", "3"])
    with pytest.raises(ConfigError, match="drop --seed"):
        settings_of(args)
    # Where to talk and where to log are not settings of the run.
    args = _parser().parse_args(["edge", "--settings", str(path), "--peer", "h:1", "--out", "x"])
    assert settings_of(args) == resolve()


def test_a_damaged_settings_file_is_a_config_error(tmp_path):
    bad = tmp_path / "settings.json"
    bad.write_text('{"controller": {}}')
    with pytest.raises(ConfigError, match="settings.json"):
        read_settings(bad)
    bad.write_text("{")
    with pytest.raises(ConfigError, match="not a settings.json"):
        read_settings(bad)


@pytest.mark.realtime
def test_the_children_fly_what_the_parent_resolved(tmp_path):
    mission = write_mission(
        tmp_path / "m.toml", name="rs", kind="circle", duration_s=2.0,
        takeoff_s=2.0, hover_s=1.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--lockstep", "--out", str(out)]
    cmd += ["--mission", mission, "--horizon", "20", "--uplink-delay-ms", "15", "--seed", "5"]
    cmd += ["--lockstep-d2-ms", "3", "--sensor-noise", "on", "--lockstep-processes", "two"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    settings = read_settings(out / "settings.json")
    assert settings.lockstep.d2_ms == 3.0 and settings.link.uplink.delay_ms == 15.0
    edge, vehicle = read_log(out / "edge.mcap"), read_log(out / "vehicle.mcap")
    want = to_dict(settings)
    for log in (edge, vehicle):
        assert json.loads(log.metadata["run_settings"]["json"]) == want
        run = log.metadata["run"]
        assert run["settings_file"] == str(out / "settings.json")
        assert "--settings" in run["argv"] and "--seed" not in run["argv"]
    assert json.loads(edge.metadata["controller_config"]["json"]) == want["controller"]
    assert json.loads(edge.metadata["link_faults"]["json"]) == want["link"]
    assert json.loads(vehicle.metadata["vehicle_config"]["json"]) == want["vehicle"]
    assert json.loads(vehicle.metadata["failsafe_config"]["json"]) == want["failsafe"]
