"""Strangers and a fence-breaking mission against the real processes over UDP on loopback.

Both flights run at once (their assertions are on the vehicle's own clock and logs, not on
wall-clock timing), so the pair costs the time of the longer one.
"""

from __future__ import annotations

import pytest

from edgempc.report import write_report
from mavlink_bridge import messages as mm
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.messages import ARM_DISARM_FORCE_MAGIC, CommandLong, ParamSet
from runlog.reader import read_log
from tests.closed_loop_util import Pair, wait_for_line, write_mission
from vehicle_sim import px4

pytestmark = pytest.mark.realtime
STRANGER = (42, 1)


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    root = tmp_path_factory.mktemp("trust")
    circle = write_mission(
        root / "circle.toml", name="short_circle", kind="circle", takeoff_s=2.0, hover_s=1.0,
        duration_s=6.0, brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip
    # A waypoint above a 2.5 m ceiling, flown without fly's pre-flight check (the edge alone
    # cannot know the vehicle's fence): the onboard failsafe is the last line.
    ceiling = write_mission(
        root / "ceiling.toml", name="above_ceiling", kind="waypoints", takeoff_s=2.0, hover_s=0.5,
        speed_mps=0.8, waypoints_m=[[0.0, 0.0, 4.0]],
    )  # fmt: skip
    fence = root / "fence.toml"
    fence.write_text("geofence_max_alt_m = 2.5\nhold_timeout_s = 2.0\n")
    stranger = Pair(root / "stranger", circle)
    fenced = Pair(root / "fenced", ceiling, vehicle_args=["--failsafe-config", str(fence)])
    try:
        wait_for_line(stranger.out / "edge.log", r"trajectory")
        attacker = MavEndpoint.connect(f"udpout:127.0.0.1:{stranger.vehicle_port()}", *STRANGER)
        attacker.send(CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM,
                                  (0.0, ARM_DISARM_FORCE_MAGIC, 0, 0, 0, 0, 0)))  # fmt: skip
        attacker.send(CommandLong(mm.MAV_CMD_DO_SET_MODE,
                                  (1.0, px4.MAIN_AUTO, px4.SUB_AUTO_LAND, 0, 0, 0, 0)))  # fmt: skip
        attacker.send(ParamSet("FS_LINK_TO_S", 10.0, mm.MAV_PARAM_TYPE_REAL32))
        attacker.close()
        rcs = {"stranger": stranger.wait_edge(120), "fenced": fenced.wait_edge(120)}
    finally:
        for pair in (stranger, fenced):
            if pair.edge.poll() is None:
                pair.edge.kill()
            pair.stop_vehicle()
    return {"stranger": stranger.out, "fenced": fenced.out, "rcs": rcs}


def test_a_strangers_force_disarm_mode_change_and_param_write_in_flight_are_refused(flights):
    out = flights["stranger"]
    assert flights["rcs"]["stranger"] == 0, (out / "edge.log").read_text()[-2000:]
    v = read_log(out / "vehicle.mcap")
    refused = [r for r in v.topic("/vehicle/refused") if r["sysid"] == STRANGER[0]]
    assert {r["what"] for r in refused} == {"ARM_DISARM", "DO_SET_MODE", "PARAM_SET FS_LINK_TO_S"}
    assert all(r["reason"] == "unknown_sender" and r["compid"] == 1 for r in refused)
    t_refused = refused[0]["t_vehicle_s"]
    transitions = v.topic("/vehicle/failsafe")
    # In EDGE from take-off to the end of the mission; disarmed only by the edge, on the ground.
    assert [m["to"] for m in transitions if m["t_vehicle_s"] > t_refused] == ["DISARMED"]
    assert transitions[-1]["cause"] == "disarmed by 255/191"
    summary = write_report(out)
    assert summary["completed"], summary["reason"]


def test_a_waypoint_above_the_fence_ceiling_holds_once_lands_and_is_not_completed(flights):
    out = flights["fenced"]
    v = read_log(out / "vehicle.mcap")
    chain = [(m["from"], m["to"]) for m in v.topic("/vehicle/failsafe")]
    assert [to for _, to in chain].count("HOLD") == 1, chain
    assert chain[-4:] == [("EDGE", "HOLD"), ("HOLD", "LAND"), ("LAND", "LANDED"),
                          ("LANDED", "DISARMED")]  # fmt: skip
    fs = {m["to"]: m for m in v.topic("/vehicle/failsafe")}
    assert fs["HOLD"]["cause"].startswith("left the geofence")
    assert fs["LAND"]["t_vehicle_s"] - fs["HOLD"]["t_vehicle_s"] == pytest.approx(2.0, abs=0.01)
    assert v.topic("/vehicle/truth")[-1]["landed"] is True
    assert flights["rcs"]["fenced"] != 0
    summary = write_report(out)
    assert summary["completed"] is False
    assert "failsafe landed it" in summary["reason"] and "geofence" in summary["reason"]
