"""Run folders and logs: a run of ours is rewritten with nothing stale left beside it, another
folder is refused without --force, and a truncated log says so in one line."""

import json

import numpy as np
import pytest

from configs.loader import to_dict
from edge_controller.missions import load_mission
from edge_controller.settings import ControllerConfig
from edgempc import cli
from edgempc.runs import FIGURES, RunDirError, prepare_run_dir
from runlog.reader import read_log
from runlog.writer import McapLog


def test_a_run_of_ours_is_cleared_before_it_is_rewritten(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("vehicle.mcap", "edge.mcap", "summary.json", "report.md", "latency.csv"):
        (run / name).write_text("old")
    (run / FIGURES[0]).write_text("old figure")
    (run / "refly").mkdir()  # not one of our files: stays
    (run / "notes.txt").write_text("mine")
    prepare_run_dir(run)
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt", "refly"]


def test_a_fleet_run_is_cleared_vehicle_folders_too(tmp_path):
    (tmp_path / "fleet.json").write_text("{}")
    v = tmp_path / "vehicle_3"
    v.mkdir()
    (v / "edge.mcap").write_text("old")
    (v / "vehicle.toml").write_text("old")
    prepare_run_dir(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_another_non_empty_folder_needs_force(tmp_path):
    (tmp_path / "thesis.tex").write_text("mine")
    with pytest.raises(RunDirError, match=r"not empty and not a run folder.*--force"):
        prepare_run_dir(tmp_path)
    prepare_run_dir(tmp_path, force=True)
    assert (tmp_path / "thesis.tex").read_text() == "mine"
    prepare_run_dir(tmp_path / "new" / "deeper")  # missing: created
    assert (tmp_path / "new" / "deeper").is_dir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunDirError, match="exists and is not a folder"):
        prepare_run_dir(tmp_path / "file")


def _edge_log(path, commands=60, filler=0):
    """A small edge log as the edge writes it: settings, the mission start, commands."""
    meta = {
        "controller_config": {"json": json.dumps(to_dict(ControllerConfig()))},
        "mission": {"json": json.dumps(to_dict(load_mission("circle")))},
        "run": {"lockstep": "false"},
    }
    log = McapLog(path, metadata=meta, chunk_size=512)
    start = {"event": "start", "start_m": [0.0, 0.0, 0.0], "t0_vehicle_s": 0.0, "cut_s": None}
    log.log("/edge/mission", start, 0)
    hover = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    for k in range(commands):
        t = 7.0 + 0.02 * k
        cmd = {"time_boot_ms": int(t * 1000), "t_ref_s": t, "x0": hover, "u": [9.81, 0.0, 0.0]}
        log.log("/edge/command", cmd | {"u_prev": [9.81, 0.0, 0.0], "source": "solve"}, k)
    for k in range(filler):
        log.log("/edge/state", {"k": k, "x": hover}, k)
    log.close()


def _cut(path):
    """The file cut in the middle of a chunk in its data section (as a killed writer leaves it)."""
    data = path.read_bytes()
    zstd = b"\x28\xb5\x2f\xfd"
    third = data.index(zstd, data.index(zstd, data.index(zstd) + 4) + 4)
    path.write_bytes(data[: third + 40])


def test_replay_of_a_truncated_log_warns_and_replays_what_is_there(tmp_path, capsys):
    _edge_log(tmp_path / "edge.mcap")
    whole = read_log(tmp_path / "edge.mcap")
    assert not whole.truncated and whole.truncation_warning("replaying") == ""
    _cut(tmp_path / "edge.mcap")
    log = read_log(tmp_path / "edge.mcap")
    n = log.message_count
    assert log.truncated and log.truncation == "ends mid-record" and 0 < n < whole.message_count
    assert cli.main(["replay", str(tmp_path / "edge.mcap"), "--resolve"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        f"edgempc replay: edge.mcap is truncated (ends mid-record): replaying the {n} "
        "messages before the cut" in err
    )
    done = json.loads((tmp_path / "replay_resolve.json").read_text())
    assert done["commands"] == len(log.topic("/edge/command"))


def test_report_of_a_truncated_log_warns(tmp_path, caplog):
    _edge_log(tmp_path / "edge.mcap", commands=0, filler=200)
    _cut(tmp_path / "edge.mcap")
    v = McapLog(tmp_path / "vehicle.mcap")
    v.log("/vehicle/failsafe", {"t_vehicle_s": 0.0, "from": "IDLE", "to": "EDGE"}, 0)
    v.close()
    (tmp_path / FIGURES[2]).write_text("a figure of an earlier report")
    from edgempc.report import write_report

    with caplog.at_level("WARNING", logger="edgempc report"):
        summary = write_report(tmp_path)
    assert summary["logs_truncated"] == {"vehicle": False, "edge": True}
    assert [r.getMessage() for r in caplog.records] == [
        read_log(tmp_path / "edge.mcap").truncation_warning("reporting on")
    ]
    assert not (tmp_path / FIGURES[2]).exists()  # nothing drawn this time: the old one went
    assert np.isnan(summary["tracking"]["rms_m"])
