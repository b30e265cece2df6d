"""The Zenoh bus: two sessions in this process on loopback TCP (an ephemeral port, no multicast).

Kept short (a few seconds in all): the machine may be running a benchmark beside the tests.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from configs.loader import ConfigError, from_dict
from edgempc.bus import EdgeBus
from edgempc.bus_config import BusConfig, load_bus_config
from edgempc.bus_encoding import decode_sample
from edgempc.bus_query import query_status, send_mission
from edgempc.bus_session import BusError, open_session
from edgempc.record import Recorder, main_record
from edgempc.watch import Watcher, main_watch, render
from runlog.reader import read_log

pytestmark = [pytest.mark.realtime, pytest.mark.timing]

VID = "uav1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(pred, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{_free_port()}"


@pytest.fixture
def edge(endpoint):
    bus = EdgeBus(VID, BusConfig(enabled=True, listen=(endpoint,)))
    yield bus
    bus.close()


@pytest.fixture
def client(endpoint, edge):
    session = open_session(BusConfig(listen=(), connect=(endpoint,)))
    yield session
    session.close()


def _collect(session, key: str) -> list[tuple[str, dict, dict]]:
    got: list[tuple[str, dict, dict]] = []

    def on_sample(sample) -> None:
        payload, bus = decode_sample(sample.payload.to_bytes())
        got.append((str(sample.key_expr), payload, bus))

    sub = session.declare_subscriber(key, on_sample)
    time.sleep(0.3)  # let the subscription reach the edge's session
    got.append(sub)  # keep it declared (and alive) for the test
    return got


def test_config_file_and_validation():
    cfg = load_bus_config()
    assert cfg.enabled is False and cfg.mode == "peer" and not cfg.multicast_scouting
    assert cfg.for_tool().connect == cfg.listen and cfg.for_tool().listen == ()
    bad = {
        "listen": ["tcp/127.0.0.1"],
        "mode": "mesh",
        "connect_timeout_ms": 0,
        "key_prefix": "edge/**",
        "queue_size": 0,
        "congestion_control": "maybe",
    }
    for key, value in bad.items():
        with pytest.raises(ConfigError, match=key if key != "listen" else "listen\\[0\\]"):
            from_dict(BusConfig, {key: value}, where="bus.toml")
    with pytest.raises(ConfigError, match="reach nobody"):
        from_dict(BusConfig, {"listen": [], "connect": []}, where="bus.toml")


def test_publish_counts_every_message_in_order(edge, client):
    got = _collect(client, f"edgempc/{VID}/command")
    n = 500
    for i in range(n):
        edge.publish("command", {"seq": 1000 + i, "u": [9.81, 0.0, 0.0]}, publish_time_ns=i)
    assert _wait_for(lambda: len(got) - 1 >= n)
    samples = [g for g in got if isinstance(g, tuple)]
    assert [b["seq"] for _, _, b in samples] == list(range(1, n + 1))
    key, payload, bus = samples[0]
    assert key == f"edgempc/{VID}/command"
    assert payload == {"seq": 1000, "u": [9.81, 0.0, 0.0]}  # the MAVLink seq survives
    assert bus["src"] == "edge" and bus["t_src_ns"] == 0 and bus["t_pub_wall_ns"] > 0
    assert edge.counters.published == n and edge.dropped == 0


def test_publish_never_blocks_without_listeners(endpoint):
    bus = EdgeBus(VID, BusConfig(listen=(endpoint,), queue_size=1000))
    try:
        payload = {"pos_ned_m": [0.0, 0.0, -1.0], "d1_ms": 0.3}
        t0 = time.perf_counter()
        for _ in range(10_000):
            bus.publish("state", payload)
        elapsed = time.perf_counter() - t0
        assert elapsed < 0.5, f"10k publish calls took {elapsed:.3f} s"
        assert _wait_for(lambda: bus.counters.published + bus.dropped == 10_000)
    finally:
        bus.close()


def test_mission_accepted_by_query_and_by_put(edge, client):
    verdict = send_mission(client, VID, {"name": "wide", "kind": "circle", "radius_m": 2.5})
    assert verdict == {"accepted": True, "name": "wide"}
    mission = edge.poll_mission()
    assert mission is not None and mission.radius_m == 2.5
    assert edge.poll_mission() is None

    replies = _collect(client, f"edgempc/{VID}/mission/reply")
    points = [[1.0, 0.0, 1.0], [1.0, 1.0, 1.5]]
    client.put(
        f"edgempc/{VID}/mission",
        json.dumps({"name": "pts", "kind": "waypoints", "waypoints_m": points}),
    )
    assert _wait_for(lambda: edge.counters.missions_accepted == 2)
    mission = edge.poll_mission()
    assert mission.name == "pts" and mission.waypoints_m == ((1.0, 0.0, 1.0), (1.0, 1.0, 1.5))
    assert _wait_for(lambda: any(isinstance(r, tuple) for r in replies))
    verdict = next(r for r in replies if isinstance(r, tuple))[1]
    assert verdict == {"accepted": True, "name": "pts", "via": "put"}


def test_malformed_mission_refused_with_the_key(edge, client):
    verdict = send_mission(client, VID, {"name": "x", "kind": "circle", "radius": 2.0})
    assert verdict["accepted"] is False
    assert "'radius'" in verdict["reason"] and "radius_m" in verdict["reason"]
    verdict = send_mission(client, VID, {"name": "x", "kind": "circle", "radius_m": 100.0})
    assert not verdict["accepted"] and "radius_m must be in" in verdict["reason"]

    replies = _collect(client, f"edgempc/{VID}/mission/reply")
    client.put(f"edgempc/{VID}/mission", b"{not json")
    assert _wait_for(lambda: any(isinstance(r, tuple) for r in replies))
    verdict = next(r for r in replies if isinstance(r, tuple))[1]
    assert not verdict["accepted"] and "not valid JSON" in verdict["reason"]
    assert edge.poll_mission() is None and edge.counters.missions_refused == 3


def test_status_queryable(edge, client):
    assert query_status(client, VID)["t_set_wall_ns"] is None
    edge.set_status({"phase": "hover", "mode": "edge", "seq": 5})
    status = query_status(client, VID)
    assert status["phase"] == "hover" and status["seq"] == 5 and status["vehicle_id"] == VID
    assert edge.counters.status_queries == 2


def _fly_a_little(edge: EdgeBus) -> None:
    edge.publish("state", {"time_boot_ms": 100, "pos_ned_m": [0, 0, -1], "d1_ms": 0.4}, 1)
    edge.publish(
        "command",
        {"phase": "trajectory", "x0": [1.0, 0.0, 1.0], "x_ref0": [1.0, 0.3, 1.4],
         "d2_ms": 2.5, "solve_ms": 1.7, "seq": 42},
        publish_time_ns=2,
    )  # fmt: skip
    edge.publish("latency", {"d1_ms": 0.4, "d2_ms": 2.5, "L_total_ms": 7.5})
    edge.publish("failsafe", {"from": "edge", "to": "hold", "reason": "link lost"})


def test_record_writes_a_readable_mcap(edge, client, tmp_path):
    rec_all = Recorder(BusConfig(), tmp_path / "all.mcap", session=client)
    rec_one = Recorder(BusConfig(), tmp_path / "one.mcap", vehicle=VID, session=client)
    time.sleep(0.3)
    _fly_a_little(edge)
    assert _wait_for(lambda: rec_one.received >= 4 and rec_all.received >= 4)
    rec_all.close()
    stats = rec_one.close()
    assert stats["received"] == 4 and stats["lost"] == {}

    one = read_log(tmp_path / "one.mcap")
    expected = {"/edge/state", "/edge/command", "/edge/latency", "/edge/failsafe"}
    assert set(one.messages) == expected
    cmd = one.topic("/edge/command")[0]
    assert cmd["seq"] == 42 and cmd["bus_seq"] == 1 and cmd["_publish_ns"] == 2
    assert one.topic("/edge/failsafe")[0]["to"] == "hold"
    assert one.metadata["bus_record"]["received"] == "4"
    assert set(read_log(tmp_path / "all.mcap").messages) == {f"/{VID}{t}" for t in expected}


def test_record_command_line(edge, endpoint, tmp_path):
    out = tmp_path / "rec"
    stop = threading.Event()

    def publisher() -> None:
        while not stop.is_set():
            edge.publish("state", {"d1_ms": 0.2})
            time.sleep(0.01)

    thread = threading.Thread(target=publisher, daemon=True)
    thread.start()
    try:
        argv = ["--connect", endpoint, "--vehicle", VID, "--seconds", "0.6", "--out", str(out)]
        assert main_record(argv) == 0
    finally:
        stop.set()
        thread.join()
    assert len(read_log(out / "bus.mcap").topic("/edge/state")) > 5


def test_watch_snapshot_shows_the_vehicle(edge, client, endpoint, capsys):
    watcher = Watcher(BusConfig(), session=client)
    time.sleep(0.3)
    _fly_a_little(edge)
    edge.publish("mission/reply", {"accepted": True, "name": "circle"})
    assert _wait_for(lambda: watcher.snapshot() and watcher.snapshot()[0]["msgs"] >= 5)
    (row,) = watcher.snapshot()
    assert row["vehicle"] == VID and row["phase"] == "trajectory" and row["failsafe"] == "hold"
    assert row["pos_err_m"] == pytest.approx(0.5)
    assert (row["d1_ms"], row["d2_ms"], row["L_total_ms"]) == (0.4, 2.5, 7.5)
    assert row["mission"] == "circle" and row["lost"] == 0 and row["age_s"] < 5
    text = render([row])
    assert "uav1" in text and "trajectory" in text and "0.500" in text
    watcher.close()

    assert main_watch(["--connect", endpoint, "--once", "--seconds", "0.3"]) == 1  # nothing new
    assert "no vehicle" in capsys.readouterr().out


def test_connect_to_nobody_is_a_quick_clear_error():
    dead = f"tcp/127.0.0.1:{_free_port()}"
    cfg = BusConfig(listen=(), connect=(dead,), connect_timeout_ms=500)
    t0 = time.monotonic()
    with pytest.raises(BusError, match=dead.replace(".", "\\.")):
        EdgeBus(VID, cfg)
    assert time.monotonic() - t0 < 5.0


def test_listen_port_taken_is_a_clear_error(edge, endpoint):
    with pytest.raises(BusError, match=f"listen {endpoint}"):
        EdgeBus("uav2", BusConfig(listen=(endpoint,)))


def test_a_nan_goes_on_the_bus_as_null_like_in_the_logs():
    import json as json_module

    import numpy as np

    from edgempc.bus_encoding import encode

    def refuse(token: str) -> None:
        raise AssertionError(f"non-standard JSON token {token}")

    data = encode({"x": float("nan"), "v": np.array([1.5, np.inf]), "ok": 2.0}, seq=1)
    body = json_module.loads(data, parse_constant=refuse)
    assert body["x"] is None and body["v"] == [1.5, None] and body["ok"] == 2.0
