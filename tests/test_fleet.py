"""A fleet on one host: K vehicle/edge pairs over UDP on loopback, each with its own sysid."""

from __future__ import annotations

import json
import tomllib

import pytest

from edgempc.fleet import (
    controller_toml,
    fleet_table,
    fly_fleet,
    free_udp_ports,
    set_toml_keys,
    vehicle_toml,
)
from edgempc.settings_io import controller_config, vehicle_config
from runlog.reader import read_log

SHORT = """\
name = "short"
kind = "circle"
duration_s = 2.0
takeoff_s = 2.0
hover_s = 1.0
brake_s = 0.5
land_speed_mps = 0.8
"""


def test_set_toml_keys_replaces_in_place_and_adds_before_the_first_table():
    text = '# head\nsystem_id = 1   # ours\nname = "a"\n\n[t]\nsystem_id = 9\n'
    out = set_toml_keys(text, {"system_id": 7, "new_key": [1.5, 2.0], "flag": True})
    assert tomllib.loads(out) == {
        "system_id": 7,
        "name": "a",
        "new_key": [1.5, 2.0],
        "flag": True,
        "t": {"system_id": 9},
    }
    assert "system_id = 7  # ours" in out and out.startswith("# head\n")
    assert set_toml_keys("a = 1\n", {"s": 'x "#" y'}) == 'a = 1\ns = "x \\"#\\" y"\n'
    with pytest.raises(TypeError):
        set_toml_keys("", {"x": object()})
    # A multi-line array's rows are not tables: the key goes after the array.
    nested = "senders = [\n  [255, 191],\n  [245, 190],\n]\n\n[params]\nx = 1\n"
    out = set_toml_keys(nested, {"system_id": 3})
    assert tomllib.loads(out)["system_id"] == 3 and "system_id" not in tomllib.loads(out)["params"]


def test_per_vehicle_configs_load_with_their_ids(tmp_path):
    for i in (1, 2, 17):
        v, c = tmp_path / f"v{i}.toml", tmp_path / f"c{i}.toml"
        v.write_text(vehicle_toml(i))
        c.write_text(controller_toml(i))
        assert vehicle_config(v).system_id == i
        ctrl = controller_config(c)
        assert ctrl.target_system == i
        # Nothing else changed.
        assert ctrl.mpc == controller_config().mpc and ctrl.rate_hz == controller_config().rate_hz


@pytest.mark.realtime
def test_free_udp_ports_are_distinct():
    ports = free_udp_ports(8)
    assert len(set(ports)) == 8


def test_fleet_table_handles_a_failed_vehicle():
    table = fleet_table([{"vehicle": 1, "completed": False, "error": "boom"}])
    header, rule, row = table.splitlines()
    assert row.split("|")[1].strip() == "1" and "NO" in row and row.count("-") >= 6


def test_fly_flags_reach_the_fleets_edges_and_vehicles(tmp_path):
    from edgempc.fleet import _EDGE_OWN, _VEHICLE_OWN, _passthrough

    key = tmp_path / "k"
    argv = ["fly", "--vehicles", "3", "--solver", "opti_ipopt", "--uplink-delay-ms", "5"]
    argv += ["--blackout", "3:1", "--blackout", "9:1", "--signing-key", str(key)]
    argv += ["--failsafe-config", "f.toml", "--horizon", "20", "--seed", "4", "--port", "9"]
    args = _fly_parser().parse_args(argv)
    assert args.vehicles == 3
    edge = _passthrough(args, "edge", _EDGE_OWN)
    assert edge[:2] == ["--solver", "opti_ipopt"] and "--horizon" not in edge

    def pair(argv, flag):
        return argv[argv.index(flag) + 1]

    assert pair(edge, "--uplink-delay-ms") == "5.0" and pair(edge, "--signing-key") == str(key)
    assert edge.count("--blackout") == 2
    assert "--seed" not in edge and "--port" not in edge and "--failsafe-config" not in edge
    veh = _passthrough(args, "vehicle", _VEHICLE_OWN)
    assert veh == ["--failsafe-config", "f.toml", "--signing-key", str(key)]


@pytest.mark.realtime
def test_two_vehicle_fleet_flies_with_distinct_sysids(tmp_path):
    mission = tmp_path / "short.toml"
    mission.write_text(SHORT)
    out = tmp_path / "fleet"
    summaries = fly_fleet(2, out, str(mission), horizon=20, rate=50.0, timeout_s=90, quiet=True)
    assert [s["vehicle"] for s in summaries] == [1, 2]
    assert len({s["port"] for s in summaries}) == 2
    sysids = set()
    for s in summaries:
        assert s["completed"] is True, s.get("reason", s.get("error"))
        assert s["edge_rc"] == 0
        assert s["tracking"]["max_m"] < 0.25, s["tracking"]
        assert s["solve_ms"]["failures"] == 0
        run = out / f"vehicle_{s['vehicle']}"
        vehicle, edge = read_log(run / "vehicle.mcap"), read_log(run / "edge.mcap")
        sysid = json.loads(vehicle.metadata["vehicle_config"]["json"])["system_id"]
        target = json.loads(edge.metadata["controller_config"]["json"])["target_system"]
        assert sysid == target == s["vehicle"]
        # The edge flies only what its own vehicle says: it commanded and the vehicle applied.
        assert len(edge.topic("/edge/command")) > 0.9 * 50 * 2
        assert len(vehicle.topic("/vehicle/command")) > 0
        sysids.add(sysid)
    assert sysids == {1, 2}
    fleet = json.loads((out / "fleet.json").read_text())
    assert fleet["vehicles"] == 2 and fleet["all_completed"] is True


def _fly_parser():
    """`edgempc fly`'s real parser, with `--vehicles` as the lead wires it."""
    from edgempc.cli import _parser
    from edgempc.fleet import add_fleet_arguments

    ap = _parser()
    sub = next(a for a in ap._actions if getattr(a, "choices", None))
    fly = sub.choices["fly"]
    if not any("--vehicles" in a.option_strings for a in fly._actions):
        add_fleet_arguments(fly)
    return ap


def test_fly_fleet_from_args_validates_before_starting(tmp_path):
    from configs.loader import ConfigError
    from edgempc.fleet import fly_fleet_from_args

    ap = _fly_parser()
    with pytest.raises(SystemExit) as exit_:  # the flag refuses it: one line, exit 2
        ap.parse_args(["fly", "--vehicles", "0", "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2
    args = ap.parse_args(["fly", "--vehicles", "2", "--out", str(tmp_path / "x")])
    args.vehicles = 0  # fly_fleet_from_args is also an API: it checks too
    with pytest.raises(ConfigError, match="--vehicles"):
        fly_fleet_from_args(args)
    args = ap.parse_args(["fly", "--vehicles", "2", "--mission", "nope", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="unknown mission"):
        fly_fleet_from_args(args)
    assert not (tmp_path / "vehicle_1").exists()
