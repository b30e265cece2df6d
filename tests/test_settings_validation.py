"""Every setting is checked where it is defined: NaN, inf, a zero time constant, a negative gain
or a runaway rate is an error naming the file, the key and the range, before anything flies."""

import dataclasses
import math
import os

import pytest

from configs.loader import ConfigError, check_finite, load
from edge_controller.model import ModelParams
from edge_controller.mpc_problem import MpcSettings
from edge_controller.settings import ControllerConfig
from failsafe.hold_controller import HoldParams
from vehicle_sim.disturbances import SensorNoiseConfig, WindConfig
from vehicle_sim.params import VehicleParams
from vehicle_sim.settings import VehicleConfig


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[model]\ndrag_x = nan\n", r"model\.drag_x must be a finite number, got nan"),
        ("[model]\ntau_roll_s = 0.0\n", r"tau_roll_s must be in \[0.01, 5.0\] s, got 0.0"),
        ("[model]\nk_roll = -1.0\n", r"\[model\] k_roll must be in \[0.1, 10.0\] rad/rad, got -1"),
        ("[model]\ndrag_z = -0.1\n", r"\[model\] drag_z must be in \[0.0, 5.0\] 1/s"),
        ("[mpc]\ndt_pred_s = inf\n", r"mpc\.dt_pred_s must be a finite number, got inf"),
        ("[mpc]\nthrust_max_mps2 = 1e9\n", r"thrust_max_mps2 must be in \[0.0, 100.0\]"),
    ],
)
def test_controller_model_section_is_validated(tmp_path, text, match):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as e:
        load(ControllerConfig, p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[wind]\nmean_ned = [nan, 0.0, 0.0]\n", r"wind\.mean_ned\[0\] must be a finite number"),
        ("[wind]\nmean_ned = [99.0, 0.0, 0.0]\n", r"mean_ned\[0\] must be in \[-50.0, 50.0\]"),
        ("[params]\nphysics_rate_hz = 1e9\n", r"physics_rate_hz must be in \[200.0, 2000.0\] Hz"),
        ("[noise]\npos_std_m = -1.0\n", r"\[noise\] pos_std_m must be in \[0.0, 10.0\] m"),
        ("[hold]\nland_speed_mps = inf\n", r"hold\.land_speed_mps must be a finite number"),
    ],
)
def test_vehicle_settings_are_validated(tmp_path, text, match):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as e:
        load(VehicleConfig, p)
    assert str(e.value).startswith(str(p))


def test_the_dataclasses_own_the_rules():
    """The same rules hold for settings built in code (and for command-line overrides)."""
    nan, inf = math.nan, math.inf
    for make in (
        lambda: ModelParams(drag_x=nan),
        lambda: ModelParams(tau_pitch_s=0.0),
        lambda: ModelParams(k_pitch=-1.0),
        lambda: WindConfig(mean_ned=(nan, 0.0, 0.0)),
        lambda: WindConfig(sigma_mps=(0.0, inf, 0.0)),
        lambda: SensorNoiseConfig(att_std_rad=nan),
        lambda: VehicleParams(physics_rate_hz=1e9),
        lambda: VehicleParams(tau_att_s=inf),
        lambda: HoldParams(kp_pos_xy_per_s=inf),
        lambda: MpcSettings(deadline_s=inf),
    ):
        with pytest.raises(ValueError):
            make()
    ModelParams(k_roll=0.1, tau_roll_s=0.01, drag_x=0.0)  # the edges of the ranges are allowed
    VehicleParams(physics_rate_hz=2000.0)


def test_check_finite_names_the_field_and_entry():
    @dataclasses.dataclass
    class S:
        a: float = 1.0
        pairs: tuple = ((0.0, 1.0), (2.0, 3.0))

    check_finite(S())
    with pytest.raises(ValueError, match=r"^a must be a finite number, got nan$"):
        check_finite(S(a=math.nan))
    with pytest.raises(ValueError, match=r"^pairs\[1\]\[0\] must be a finite number, got -inf$"):
        check_finite(S(pairs=((0.0, 1.0), (-math.inf, 3.0))))


@pytest.mark.parametrize("text", ["", "# only a comment\n\n   # and another\n"])
def test_an_empty_file_is_an_error(tmp_path, text):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"c\.toml: empty \(no settings\): delete it or give"):
        load(ControllerConfig, p)


def test_unusable_paths_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"is a directory, not a settings file"):
        load(ControllerConfig, tmp_path)
    p = tmp_path / "latin1.toml"
    p.write_bytes("rate_hz = 50.0 # caf\xe9\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1\.toml: not UTF-8 text \(byte \d+\)"):
        load(ControllerConfig, p)
    with pytest.raises(ConfigError, match=r"nope\.toml: file not found"):
        load(ControllerConfig, tmp_path / "nope.toml")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_file_is_named(tmp_path):
    p = write(tmp_path, "rate_hz = 50.0\n")
    os.chmod(p, 0)
    with pytest.raises(ConfigError, match=r"cannot read the file \(permission denied\)"):
        load(ControllerConfig, p)
