"""Foxglove, after the fact and live. The MCAP logs carry the frame tree (foxglove.FrameTransform
on /tf: world -> model, world -> ned) beside the poses, so Foxglove's 3-D panel draws the edge's
reference and estimate (frame "model") and the true pose (frame "ned") in one world; and
`--foxglove PORT` serves the same channels over Foxglove's WebSocket protocol while it flies."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from edgempc.inprocess import fly_in_process
from edgempc.run_settings import resolve
from mavlink_bridge import frames
from runlog.reader import read_log
from tests.closed_loop_util import write_mission

ROOT = Path(__file__).resolve().parents[1]


def short_mission(path: Path, duration_s: float = 3.0) -> str:
    return write_mission(
        path, name="fx", kind="circle", duration_s=duration_s, takeoff_s=2.0, hover_s=0.5,
        brake_s=0.5, land_speed_mps=0.8,
    )  # fmt: skip


def schemas(path: Path) -> dict[str, str]:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}


def apply(tf: dict, p_child: np.ndarray) -> np.ndarray:
    """A child-frame point in the parent frame: q p q* + t (Hamilton product, w-x-y-z)."""
    r = tf["rotation"]
    w, v = r["w"], np.array([r["x"], r["y"], r["z"]])
    p = np.asarray(p_child, dtype=float)
    rotated = p + 2.0 * np.cross(v, np.cross(v, p) + w * p)
    return rotated + np.array([tf["translation"][k] for k in "xyz"])


def test_the_logs_put_reference_estimate_and_truth_in_one_world(tmp_path):
    settings = resolve(lockstep=True, mission=short_mission(tmp_path / "m.toml"), seed=2)
    assert fly_in_process(settings, tmp_path).code == 0
    for name in ("edge.mcap", "vehicle.mcap"):
        kinds = schemas(tmp_path / name)
        assert kinds["/tf"] == "foxglove.FrameTransform", name
    kinds = schemas(tmp_path / "edge.mcap") | schemas(tmp_path / "vehicle.mcap")
    for topic in ("/edge/pose", "/edge/reference", "/vehicle/pose"):
        assert kinds[topic] == "foxglove.PoseInFrame", topic
    edge, vehicle = read_log(tmp_path / "edge.mcap"), read_log(tmp_path / "vehicle.mcap")
    tf = {m["child_frame_id"]: m for m in vehicle.topic("/tf")}
    assert {m["parent_frame_id"] for m in tf.values()} == {"world"}
    # The same point, in "ned" (the vehicle's) and in "model" (the edge's), lands on one world
    # point through the logged transforms: the frames' own conversion, not a second rule.
    p_ned = np.array([1.0, 2.0, -3.0])
    world_from_ned = apply(tf["ned"], p_ned)
    world_from_model = apply(tf["model"], frames.ned_to_model_vec(p_ned))
    assert world_from_ned == pytest.approx(world_from_model)
    # And the true pose and the edge's estimate of it agree in the world (noise off).
    truth = vehicle.topic("/vehicle/pose")[len(vehicle.topic("/vehicle/pose")) // 2]
    t = truth["timestamp"]["sec"] + truth["timestamp"]["nsec"] / 1e9
    est = min(
        edge.topic("/edge/pose"),
        key=lambda m: abs(m["timestamp"]["sec"] + m["timestamp"]["nsec"] / 1e9 - t),
    )
    p_true = apply(tf["ned"], np.array([truth["pose"]["position"][k] for k in "xyz"]))
    p_est = apply(tf["model"], np.array([est["pose"]["position"][k] for k in "xyz"]))
    assert np.linalg.norm(p_true - p_est) < 0.1
    refs = edge.topic("/edge/reference")
    assert len(refs) == len(edge.topic("/edge/pose")) and refs[0]["frame_id"] == "model"


def subscribe_and_read(websocket, port: int, topics: tuple[str, ...], alive) -> tuple[dict, dict]:
    """Connect to ws://127.0.0.1:PORT as Foxglove does, subscribe to `topics` as they are
    advertised, and read until one message of each came: (channels advertised, a message
    of each topic)."""
    ws = None
    end = time.monotonic() + 30
    while ws is None and time.monotonic() < end and alive():
        try:
            ws = websocket.create_connection(
                f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], timeout=10
            )
        except OSError:
            time.sleep(0.05)
    assert ws is not None, f"no Foxglove server on port {port}"
    channels: dict[str, dict] = {}
    subscribed: dict[int, str] = {}
    got: dict[str, dict] = {}

    def subscribe(ch: dict) -> None:
        sub = len(subscribed) + 1
        subscribed[sub] = ch["topic"]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub, "channelId": ch["id"]}]}))  # fmt: skip

    end = time.monotonic() + 20
    retry = time.monotonic() + 1.0
    ws.settimeout(0.5)
    while len(got) < len(topics) and time.monotonic() < end:
        if time.monotonic() >= retry:  # a subscription the server did not take: again
            retry = time.monotonic() + 1.0
            for topic in set(topics) - set(got):
                if topic in channels:
                    subscribe(channels[topic])
        try:
            msg = ws.recv()
        except websocket.WebSocketTimeoutException:
            continue
        except websocket.WebSocketConnectionClosedException:
            break  # the flight is over: the caller's assertions say what was missing
        if isinstance(msg, str):
            doc = json.loads(msg)
            for ch in doc.get("channels", []) if doc.get("op") == "advertise" else []:
                channels[ch["topic"]] = ch
                if ch["topic"] in topics:
                    subscribe(ch)
        elif msg[0] == 1:  # message data: op, subscription id (u32), log time (u64), payload
            (sub,) = struct.unpack_from("<I", msg, 1)
            got[subscribed[sub]] = json.loads(msg[13:])
    ws.close()
    return channels, got


@pytest.mark.realtime
def test_fly_serves_the_poses_live_to_a_websocket_client(tmp_path):
    """A real-time flight (two processes): the edge's server on PORT, the vehicle's on PORT+1."""
    websocket = pytest.importorskip("websocket")
    from edgempc.fly import free_udp_port

    port = free_udp_port()  # a free TCP port too, in practice (loopback, both unbound)
    fly = subprocess.Popen(
        [sys.executable, "-m", "edgempc.cli", "fly", "--mission",
         short_mission(tmp_path / "m.toml", 4.0), "--out", str(tmp_path / "run"), "--foxglove",
         str(port)],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "fly.log").open("w"),
    )  # fmt: skip
    alive = lambda: fly.poll() is None  # noqa: E731
    try:
        edge_ch, edge_got = subscribe_and_read(
            websocket, port, ("/edge/pose", "/edge/reference", "/tf"), alive
        )
        veh_ch, veh_got = subscribe_and_read(websocket, port + 1, ("/vehicle/pose", "/tf"), alive)
    finally:
        fly.send_signal(signal.SIGINT)  # seen enough: the flight need not run to its end
        fly.wait(30)
    assert edge_ch["/tf"]["schemaName"] == "foxglove.FrameTransform"
    assert edge_ch["/edge/pose"]["schemaName"] == "foxglove.PoseInFrame"
    assert edge_got["/edge/pose"]["frame_id"] == "model"
    assert edge_got["/edge/reference"]["frame_id"] == "model"
    assert {edge_got["/tf"]["child_frame_id"], veh_got["/tf"]["child_frame_id"]} <= {"model", "ned"}
    assert veh_got["/vehicle/pose"]["frame_id"] == "ned"
