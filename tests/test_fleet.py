"""A fleet on one host: K vehicle/edge pairs over UDP on loopback, each with its own sysid."""

from __future__ import annotations

import dataclasses
import json
import tomllib

import pytest

from configs.loader import ConfigError
from configs.toml_writer import dump_toml, set_toml_keys
from deploy.generate import controller_toml, vehicle_toml
from edgempc.fleet import fleet_table, fly_fleet, free_udp_ports, pair_settings
from edgempc.run_settings import from_args, read_settings, resolve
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


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), [1.0, float("-inf")]])
def test_the_toml_writer_refuses_what_the_loader_refuses(bad):
    # The loader refuses nan/inf in a file, so the writer never writes one.
    with pytest.raises(ConfigError, match="finite"):
        set_toml_keys("a = 1\n", {"x": bad})
    with pytest.raises(ConfigError, match="finite"):
        dump_toml({"t": {"x": bad}})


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


def test_fly_flags_reach_every_pair_of_the_fleet(tmp_path):
    key = tmp_path / "k"
    fs = tmp_path / "f.toml"
    fs.write_text("link_timeout_s = 0.7\n")
    argv = ["fly", "--vehicles", "3", "--solver", "opti_ipopt", "--uplink-delay-ms", "5"]
    argv += ["--blackout", "3:1", "--blackout", "9:1", "--signing-key", str(key)]
    argv += ["--failsafe-config", str(fs), "--horizon", "20", "--seed", "4", "--port", "9"]
    args = _fly_parser().parse_args(argv)
    assert args.vehicles == 3
    fleet = from_args(args)
    for sysid in (1, 2, 3):
        pair = pair_settings(fleet, sysid)
        assert pair.vehicle.system_id == pair.controller.target_system == sysid
        assert pair.vehicle.seed == pair.link.seed == 4 + sysid - 1
        assert pair.controller.mpc.solver == "opti_ipopt" and pair.controller.mpc.horizon == 20
        assert pair.link.uplink.delay_ms == 5.0 and len(pair.link.blackouts_s) == 2
        assert pair.signing_key == str(key) and pair.failsafe.link_timeout_s == 0.7
        # Nothing else differs from the fleet's settings.
        back = dataclasses.replace(
            pair,
            vehicle=dataclasses.replace(pair.vehicle, system_id=1, seed=4),
            controller=dataclasses.replace(pair.controller, target_system=1),
            link=dataclasses.replace(pair.link, seed=4),
        )
        assert back == fleet


def test_a_fleet_child_flies_its_pairs_settings_file(tmp_path):
    from edgempc.child_argv import settings_child
    from edgempc.cli import _parser
    from edgempc.run_settings import settings_of, write_settings

    pair = pair_settings(resolve(horizon=30, seed=2), 2)
    path = write_settings(pair, tmp_path)
    for side in ("edge", "vehicle"):
        argv = settings_child(side, path, "udpin:127.0.0.1:1", tmp_path)
        args = _parser().parse_args(argv[3:])  # after `python -m edgempc.cli`
        assert args.cmd == side and settings_of(args) == pair == read_settings(path)


@pytest.mark.realtime
def test_two_vehicle_fleet_of_pairs_flies_with_distinct_sysids(tmp_path):
    mission = tmp_path / "short.toml"
    mission.write_text(SHORT)
    out = tmp_path / "fleet"
    settings = resolve(mission=str(mission), horizon=20, rate_hz=50.0)
    summaries = fly_fleet(2, out, settings, timeout_s=90, quiet=True, processes="pairs")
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
