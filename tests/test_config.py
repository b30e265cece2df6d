"""Config files: the shipped ones load, and a bad one names the file, the key and the range."""

from pathlib import Path

import pytest

from configs.loader import MISSION_DIR, ConfigError, load
from edge_controller.missions import MissionConfig, load_mission
from edge_controller.settings import ControllerConfig
from edgempc.settings_io import controller_config, failsafe_config, vehicle_config
from vehicle_sim.settings import VehicleConfig


def test_shipped_configs_load():
    assert controller_config().mpc.horizon == 40
    assert vehicle_config().params.physics_rate_hz >= 200
    assert failsafe_config().link_timeout_s == 0.25
    for path in MISSION_DIR.glob("*.toml"):
        assert load(MissionConfig, path).name == path.stem


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_typo_names_file_key_and_suggests(tmp_path):
    p = write(tmp_path, "rate_hz = 50.0\n[mpc]\nhorizn = 40\n")
    with pytest.raises(ConfigError) as e:
        load(ControllerConfig, p)
    msg = str(e.value)
    assert str(p) in msg and "mpc.horizn" in msg and "did you mean 'horizon'" in msg


def test_out_of_range_names_the_range(tmp_path):
    p = write(tmp_path, "[mpc]\nhorizon = 101\n")
    with pytest.raises(ConfigError, match=r"\[mpc\] horizon .*20.*100.*101"):
        load(ControllerConfig, p)
    p = write(tmp_path, "rate_hz = 500.0\n")
    with pytest.raises(ConfigError, match=r"rate_hz must be in \[20.0, 100.0\] Hz, got 500.0"):
        load(ControllerConfig, p)


def test_wrong_type_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="rate_hz must be a number"):
        load(ControllerConfig, write(tmp_path, 'rate_hz = "fast"\n'))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(ControllerConfig, write(tmp_path, "rate_hz = = 3\n"))
    with pytest.raises(ConfigError, match="params.drag_per_s must have 3 entries"):
        load(VehicleConfig, write(tmp_path, "[params]\ndrag_per_s = [0.1, 0.1]\n"))


def test_command_line_overrides_are_validated():
    assert controller_config(horizon=100, rate_hz=100.0).mpc.horizon == 100
    with pytest.raises(ConfigError, match="horizon"):
        controller_config(horizon=19)
    with pytest.raises(ConfigError, match="rate_hz"):
        controller_config(rate_hz=10.0)


def test_mission_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown mission 'nope'; known: circle"):
        load_mission("nope")
    p = write(tmp_path, 'name = "w"\nkind = "waypoints"\nwaypoints_m = [[1.0, 0.0, 0.1]]\n')
    with pytest.raises(ConfigError, match=r"waypoints_m\[0\] must be finite with z >= 0.3"):
        load_mission(str(p))
    p = write(tmp_path, 'name = "c"\nkind = "square"\n')
    with pytest.raises(ConfigError, match=r"kind must be one of \[.circle., .spiral."):
        load_mission(str(p))
