"""replay --resolve: a recorded run's commands reproduced offline; another config shows the
difference; a foreign or truncated log gets an error that names what is missing."""

import json
import subprocess
import sys

import pytest

from edgempc.replay import edge_log, resolve
from edgempc.settings_io import controller_config
from runlog.reader import LogError, read_log
from tests.closed_loop_util import write_mission

pytestmark = pytest.mark.realtime


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    mission = write_mission(
        tmp / "m.toml", name="short", kind="circle", duration_s=3.0, takeoff_s=2.0, hover_s=1.0,
        brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    out = tmp / "run"
    cmd = [sys.executable, "-m", "edgempc.cli", "fly", "--out", str(out), "--mission", mission]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def test_resolve_reproduces_the_logged_commands(run):
    out = resolve(edge_log(run))
    assert out["commands"] > 300 and out["same_config"]
    assert max(out["max_abs"].values()) <= 1e-6


def test_resolve_with_another_config_shows_the_difference(run, tmp_path):
    other = tmp_path / "c.toml"
    other.write_text("rate_hz = 50.0\n[mpc]\nq_du = [0.5, 12.0, 12.0]\n")
    out = resolve(edge_log(run), controller_config(other))
    assert not out["same_config"] and max(out["max_abs"].values()) > 1e-3


def test_cli_writes_the_comparison(run):
    proc = subprocess.run(
        [sys.executable, "-m", "edgempc.cli", "replay", str(run), "--resolve"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "T_mps2" in proc.stdout
    assert json.loads((run / "replay_resolve.json").read_text())["commands"] > 300


def test_foreign_and_truncated_logs_are_named(run, tmp_path):
    with pytest.raises(LogError, match="missing controller_config, mission, /edge/command"):
        edge_log(run / "vehicle.mcap")
    cut = tmp_path / "edge.mcap"
    cut.write_bytes((run / "edge.mcap").read_bytes()[:200])
    with pytest.raises(LogError, match="truncated MCAP: the file ends after 200 bytes"):
        edge_log(cut)
    # A log with the run's settings but killed before any command or mission event.
    from runlog.writer import McapLog

    log = read_log(run / "edge.mcap")
    half = McapLog(tmp_path / "half.mcap", metadata=log.metadata)
    for m in log.topic("/edge/state")[:20]:
        half.log("/edge/state", {k: v for k, v in m.items() if not k.startswith("_")}, 0)
    half.close()
    with pytest.raises(LogError, match="missing /edge/command, /edge/mission"):
        edge_log(tmp_path / "half.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="not a readable MCAP file"):
        edge_log(junk)
