"""The README's two-host commands with each host a network namespace (tests/netns_util.py):
the vehicle in one, the edge in another, a Zenoh router in a third, on private addresses. The
edge's bus joins the router by endpoint (no scouting across hosts); `watch --once`, `record` and
a mission put run in the router's host. Across namespaces CLOCK_MONOTONIC is still one clock, so
the report holds TIMESYNC's estimate against the exact offset."""

from __future__ import annotations

import json

import pytest

from edgempc.report import write_report
from runlog.reader import read_log
from tests.closed_loop_util import wait_for_line, write_mission
from tests.netns_util import netns_hosts  # noqa: F401  (the fixture)

pytestmark = [pytest.mark.realtime, pytest.mark.timing]

DELAY_MS = 10.0  # injected each way: a symmetric link


def test_circle_between_hosts_via_router(netns_hosts, tmp_path):  # noqa: F811
    hosts = netns_hosts("router", "vehicle", "edge")
    router_ep = f"tcp/{hosts.addr('router')}:7447"
    bus = tmp_path / "bus.toml"
    bus.write_text(f'enabled = true\nmode = "client"\nlisten = []\nconnect = ["{router_ep}"]\n')
    # The edge's own mission only hovers; the circle is put from the router's host.
    hover = write_mission(
        tmp_path / "hover.toml", name="hover_wait", kind="hover", duration_s=30.0,
        takeoff_s=1.5, hover_s=0.5,
    )  # fmt: skip
    circle = write_mission(
        tmp_path / "circle.toml", name="circle_put", kind="circle", duration_s=3.0,
        takeoff_s=1.5, hover_s=1.0, radius_m=1.0, period_s=12.0, ramp_s=1.0, brake_s=0.5,
        land_speed_mps=0.8,
    )  # fmt: skip
    run = tmp_path / "run"
    run.mkdir()
    router = hosts.start("router", ["router", "--listen", "tcp/0.0.0.0:7447"], "router.log")
    wait_for_line(tmp_path / "router.log", "listening", 30)
    local = ["--connect", "tcp/127.0.0.1:7447"]
    record = hosts.start("router", ["record", "--out", str(run / "bus.mcap"), *local], "rec.log")
    delays = ["--uplink-delay-ms", str(DELAY_MS), "--downlink-delay-ms", str(DELAY_MS)]
    # The README's two hosts: the edge listens, the vehicle sends to the edge's address.
    edge = hosts.start(
        "edge",
        ["edge", "--connect", "udpin:0.0.0.0:14540", "--mission", hover, "--bus", "on",
         "--bus-config", str(bus), "--out", str(run), *delays],
        "edge.log",
    )  # fmt: skip
    vehicle = hosts.start(
        "vehicle",
        ["vehicle", "--connect", f"udpout:{hosts.addr('edge')}:14540", "--out", str(run)],
        "vehicle.log",
    )
    wait_for_line(tmp_path / "edge.log", r"t=\s*2\.0 s  trajectory", 60)

    watch = hosts.run("router", ["watch", "--once", *local])
    assert watch.returncode == 0, watch.stdout + watch.stderr
    assert "vehicle1" in watch.stdout and "trajectory" in watch.stdout, watch.stdout
    put = hosts.run("router", ["mission", circle, "--vehicle", "vehicle1", *local])
    assert put.returncode == 0, put.stdout + put.stderr
    assert json.loads(put.stdout)["accepted"] is True

    assert edge.wait(90) == 0, (tmp_path / "edge.log").read_text()
    assert hosts.stop(vehicle) == 0
    assert hosts.stop(record) == 0, (tmp_path / "rec.log").read_text()
    hosts.stop(router)

    s = write_report(run)
    assert s["completed"], s["reason"]
    flown = [
        m for m in read_log(run / "edge.mcap").topic("/edge/mission") if m["event"] == "switch"
    ]
    assert [m["mission"]["name"] for m in flown] == ["circle_put"]  # the put, flown
    assert s["tracking"]["max_m"] <= 0.25 and s["tracking"]["rms_m"] <= 0.10, s["tracking"]
    lat, parts = s["latency_ms"], s["d1_parts_ms"]
    # d1 is the trip plus how late the vehicle sent the state (its share on a loaded host):
    # the trip is the injected delay; d_down is the trip alone.
    assert abs(parts["transit"]["median"] - DELAY_MS) <= 1.0, parts
    assert abs(lat["d1"]["median"] - parts["vehicle"]["median"] - DELAY_MS) <= 1.0, parts
    assert abs(lat["d_down"]["median"] - DELAY_MS) <= 1.0, lat["d_down"]
    clock = s["clock"]
    assert clock["source"] == "shared_monotonic"
    assert abs(clock["timesync_error_ms"]) <= 0.5, clock
    assert "TIMESYNC's estimate" in (run / "report.md").read_text()

    recorded = read_log(run / "bus.mcap")
    assert recorded.topic("/vehicle1/edge/command"), sorted(recorded.messages)
    switches = [m for m in recorded.topic("/vehicle1/edge/mission") if m.get("event") == "switch"]
    assert switches and switches[0]["mission"]["name"] == "circle_put"
