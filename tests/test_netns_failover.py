"""Edge fail-over across hosts (network namespaces, tests/netns_util.py): the vehicle listens
(udpin) in one host, the primary edge and a hot standby dial it from two others, both on the
bus through a Zenoh router in a fourth; MAVLink signed with one key, each edge its own link id.
The primary is SIGKILLed mid-circle: the standby takes the flight over from the vehicle's HOLD
(or its ride-through on the dead edge's plan) and lands it; the primary, started again, stands
by instead of fighting it."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from edgempc.report import write_report
from mavlink_bridge.signing import write_key
from runlog.reader import read_log
from tests.closed_loop_util import wait_for_line, write_mission
from tests.netns_util import netns_hosts  # noqa: F401  (the fixture)

pytestmark = [pytest.mark.realtime, pytest.mark.timing]


def test_standby_takes_over_from_a_killed_primary(netns_hosts, tmp_path):  # noqa: F811
    hosts = netns_hosts("router", "vehicle", "edgea", "edgeb")
    bus = tmp_path / "bus.toml"
    bus.write_text(
        f'enabled = true\nmode = "client"\nlisten = []\n'
        f'connect = ["tcp/{hosts.addr("router")}:7447"]\n'
    )
    vehicle_cfg = tmp_path / "vehicle.toml"
    # A new peer as soon as the old one is past the failsafe's link timeout (0.25 s).
    vehicle_cfg.write_text("peer_silence_s = 0.25\n")
    key = tmp_path / "key"
    write_key(key)
    mission = write_mission(
        tmp_path / "circle.toml", name="circle_fo", kind="circle", duration_s=4.0,
        takeoff_s=1.5, hover_s=0.5, radius_m=1.0, period_s=20.0, ramp_s=1.0, brake_s=0.5,
        land_speed_mps=0.8,
    )  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    router = hosts.start("router", ["router"], "router.log")
    wait_for_line(tmp_path / "router.log", "listening", 30)
    vehicle = hosts.start(
        "vehicle",
        ["vehicle", "--connect", "udpin:0.0.0.0:14550", "--vehicle-config", str(vehicle_cfg),
         "--signing-key", str(key), "--out", str(run)],
        "vehicle.log",
    )  # fmt: skip
    dial = ["--connect", f"udpout:{hosts.addr('vehicle')}:14550", "--mission", mission]
    common = [*dial, "--bus", "on", "--bus-config", str(bus), "--signing-key", str(key)]
    common += ["--out", str(run)]
    standby = hosts.start("edgeb", ["edge", "--standby", "--edge-id", "b", *common], "b.log")
    wait_for_line(tmp_path / "b.log", "standing by", 60)
    primary = hosts.start("edgea", ["edge", *common], "a.log")
    wait_for_line(tmp_path / "a.log", r"t=\s*2\.0 s  trajectory", 60)
    wait_for_line(tmp_path / "vehicle.log", "IDLE->EDGE", 5)
    # Mid-circle: a second into the trajectory, by the primary's own clock of events.

    time.sleep(1.0)
    primary.send_signal(signal.SIGKILL)
    primary.wait(10)
    wait_for_line(tmp_path / "b.log", "took the flight over", 20)
    back = hosts.start("edgea", ["edge", "--edge-id", "a2", *common], "a2.log")
    assert standby.wait(60) == 0, (tmp_path / "b.log").read_text()
    assert back.wait(30) == 0, (tmp_path / "a2.log").read_text()
    assert "b flies vehicle1: standing by" in (tmp_path / "a2.log").read_text()
    assert hosts.stop(vehicle) == 0
    hosts.stop(router)

    s = write_report(run)
    assert s["completed"], s["reason"]
    modes = [(t["from"], t["to"]) for t in s["failsafe"]["transitions"]]
    flown = modes[modes.index(("IDLE", "EDGE")) + 1 :]
    # The vehicle flies on board while no edge commands it: on the dead edge's plan
    # (RIDE_THROUGH) or holding, and is handed back to the standby.
    onboard = flown[0][1]
    assert onboard in ("RIDE_THROUGH", "HOLD"), modes
    assert flown[:2] == [("EDGE", onboard), (onboard, "EDGE")], modes
    assert all(to != "LAND" for _, to in modes), modes
    fs = s["failsafe"]
    assert fs["hold_s"] + fs.get("ride_through_s", 0.0) <= 1.5, fs
    assert s["tracking"]["max_m"] <= 0.4, s["tracking"]
    parts = {p["log"]: p for p in s["edges"]}
    assert parts["edge.mcap"]["commands"] > 0 and not parts["edge.mcap"]["completed"]
    b = parts["edge-b.mcap"]
    assert b["completed"] and b["took_over_at_vehicle_s"] is not None
    assert parts["edge-a2.mcap"]["commands"] == 0  # the primary that came back only followed
    # Exactly one sender at a time, by the vehicle's log: link 0 (primary), then link 1.
    senders = s["senders"]
    assert [r["link_id"] for r in senders] == [0, 1], senders
    gap_s = senders[1]["first_s"] - senders[0]["last_s"]
    assert 0.25 <= gap_s <= 0.25 + 0.5, senders  # link timeout, then detection and sync
    assert not {"wrong_key", "replayed", "unsigned"} & set(s["refused"]), s["refused"]

    # Resumed at the vehicle's mission time, and handed back without a thrust step.
    edge_b = read_log(run / "edge-b.mcap")
    first = edge_b.topic("/edge/command")[0]
    t0 = next(m for m in edge_b.topic("/edge/mission") if m["event"] == "start")["t0_vehicle_s"]
    assert abs(first["t_mission_s"] - (first["time_boot_ms"] / 1000.0 - t0)) < 1e-9
    truth = read_log(run / "vehicle.mcap").topic("/vehicle/truth")
    t = np.array([m["t_vehicle_s"] for m in truth])
    thrust = np.array([m["thrust_cmd_norm"] for m in truth])
    back_at = next(tr["t_s"] for tr in fs["transitions"] if tr["from"] == onboard)
    near = (t >= back_at - 0.05) & (t <= back_at + 0.5)
    assert np.abs(np.diff(thrust[near])).max() <= 0.03, np.abs(np.diff(thrust[near])).max()
