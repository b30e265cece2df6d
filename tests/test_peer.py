"""A udpin link talks to one peer: the lock rule (pure), the endpoint that judges candidates,
real UDP sockets with a stranger, and the exclusive bind (link and CLI)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from mavlink_bridge.codec import MavCodec
from mavlink_bridge.endpoint import MavEndpoint
from mavlink_bridge.link import Datagram, Endpoint, UdpLink, open_link
from mavlink_bridge.messages import Heartbeat, SetAttitudeTarget
from mavlink_bridge.peer import PeerLock, Verdict
from mavlink_bridge.signing import SigningKey

S = 1_000_000_000  # ns
A, B, C = ("10.0.0.1", 14580), ("10.0.0.2", 14580), ("10.0.0.3", 5000)
KEY, OTHER = bytes(range(32)), bytes(range(1, 33))


# -- the rule, pure ---------------------------------------------------------------------------


def test_no_peer_everyone_is_a_candidate_then_the_first_adopted_is_kept():
    lock = PeerLock(silence_s=2.0)
    assert lock.classify(A, 0) is Verdict.CANDIDATE
    assert lock.classify(B, 0) is Verdict.CANDIDATE and lock.foreign == 0
    lock.adopt(A, 0)
    assert lock.peer == A and lock.switches == 0
    assert lock.classify(A, 1 * S) is Verdict.PEER
    assert [lock.classify(B, 1 * S + i) for i in range(100)] == [Verdict.FOREIGN] * 100
    assert lock.foreign == 100 and lock.peer == A


def test_a_stranger_is_a_candidate_only_after_the_peer_was_silent_for_the_timeout():
    lock = PeerLock(silence_s=2.0)
    lock.adopt(A, 0)
    assert lock.classify(A, 5 * S) is Verdict.PEER  # heard: the silence restarts here
    assert lock.classify(B, 7 * S - 1) is Verdict.FOREIGN
    assert lock.classify(B, 7 * S) is Verdict.CANDIDATE
    assert lock.peer == A  # a candidate is not a peer until adopted
    lock.refuse()  # its datagram held nothing valid
    assert lock.peer == A and lock.foreign == 2


def test_a_switch_is_logged_with_both_addresses_and_counted(caplog):
    lock = PeerLock(silence_s=2.0)
    lock.adopt(A, 0)
    assert lock.classify(B, 3 * S) is Verdict.CANDIDATE
    with caplog.at_level("WARNING", logger="edgempc.link"):
        lock.adopt(B, 3 * S)
    assert lock.peer == B and lock.switches == 1
    assert "10.0.0.1:14580" in caplog.text and "10.0.0.2:14580" in caplog.text
    assert lock.classify(A, 3 * S + 1) is Verdict.FOREIGN  # the old peer is a stranger now


def test_a_configured_peer_is_never_switched():
    lock = PeerLock(configured=A, silence_s=2.0)
    assert lock.peer == A
    assert lock.classify(B, 0) is Verdict.FOREIGN
    assert lock.classify(B, 1000 * S) is Verdict.FOREIGN  # A never heard: still A
    lock.adopt(B, 1000 * S)  # even a caller that insists
    assert lock.peer == A and lock.switches == 0 and lock.foreign == 3
    assert lock.classify(A, 1000 * S) is Verdict.PEER


# -- the endpoint judges a candidate by decoding it ---------------------------------------------


class ScriptedUdp:
    """A link with a peer lock whose datagrams the test writes (source and stamp included)."""

    is_stream = False

    def __init__(self, lock: PeerLock) -> None:
        self.peer_lock = lock
        self.inbox: list[Datagram] = []

    def recv(self, timeout_s: float) -> list[Datagram]:
        out, self.inbox = self.inbox, []
        return [d for d in out if self.peer_lock.classify(d.source, d.t_rx_ns) != Verdict.FOREIGN]

    def send(self, data: bytes) -> bool:
        return True

    def close(self) -> None:
        pass


def _edge(signing: SigningKey | None = None) -> tuple[MavEndpoint, ScriptedUdp]:
    link = ScriptedUdp(PeerLock(silence_s=2.0))
    return MavEndpoint(link, 255, 190, signing), link


def test_garbage_never_takes_the_lock_a_valid_frame_does():
    ep, link = _edge()
    good = MavCodec(1, 1).encode(Heartbeat())
    link.inbox = [Datagram(os.urandom(20), 0, C), Datagram(good, 1, A), Datagram(good, 2, B)]
    got = ep.poll(0.0)
    assert ep.peer_lock.peer == A and len(got) == 1  # B came in the same batch: foreign
    assert ep.foreign_datagrams == 2 and ep.peer_switches == 0


def test_with_signing_only_a_signed_frame_takes_the_lock():
    ep, link = _edge(SigningKey(KEY))
    unsigned = MavCodec(1, 1).encode(Heartbeat())
    wrong = MavCodec(1, 1, SigningKey(OTHER)).encode(Heartbeat())
    signed = MavCodec(1, 1, SigningKey(KEY)).encode(Heartbeat())
    link.inbox = [Datagram(unsigned, 0, C), Datagram(wrong, 1, B), Datagram(signed, 2, A)]
    assert len(ep.poll(0.0)) == 1 and ep.peer_lock.peer == A
    # After A's silence, B may take over only with a signed frame.
    t = 2 * S + 2
    link.inbox = [Datagram(wrong, t, B), Datagram(unsigned, t + 1, B)]
    assert ep.poll(0.0) == [] and ep.peer_lock.peer == A
    signed_b = MavCodec(1, 1, SigningKey(KEY)).encode(Heartbeat())
    link.inbox = [Datagram(signed_b, t + 2, B)]
    assert len(ep.poll(0.0)) == 1 and ep.peer_lock.peer == B and ep.peer_switches == 1


def test_signing_mismatch_is_named():
    cmd = SetAttitudeTarget(0, (1.0, 0.0, 0.0, 0.0), 0.5)
    ep, link = _edge(SigningKey(KEY))
    link.inbox = [Datagram(MavCodec(1, 1, SigningKey(OTHER)).encode(cmd), i, A) for i in range(3)]
    ep.poll(0.0)
    assert ep.signing_problem() == "frames arrive signed with another key (3)"
    ep, link = _edge(SigningKey(KEY))
    link.inbox = [Datagram(MavCodec(1, 1).encode(cmd), 0, A)]
    ep.poll(0.0)
    assert "unsigned frames and we require signing (1)" in ep.signing_problem()
    ep, link = _edge()
    link.inbox = [Datagram(MavCodec(1, 1, SigningKey(KEY)).encode(cmd), 0, A)]
    assert len(ep.poll(0.0)) == 1  # pymavlink takes a signed frame unchecked without a key
    assert "signs its frames and we have no signing key (1)" in ep.signing_problem()
    ep, link = _edge(SigningKey(KEY))
    link.inbox = [Datagram(MavCodec(1, 1, SigningKey(KEY)).encode(cmd), 0, A)]
    ep.poll(0.0)
    assert ep.signing_problem() is None


def test_a_wrong_key_is_warned_about_once(caplog):
    ep, link = _edge(SigningKey(KEY))
    wrong = MavCodec(1, 1, SigningKey(OTHER))
    with caplog.at_level("WARNING", logger="edgempc.link"):
        for i in range(5):
            link.inbox = [Datagram(wrong.encode(Heartbeat()), i, A)]
            ep.poll(0.0)
    warnings = [r for r in caplog.records if "another key" in r.getMessage()]
    assert len(warnings) == 1 and ep.stats.bad == {"wrong_key": 5}


# -- real sockets ---------------------------------------------------------------------------------


def _drain(ep: MavEndpoint, seconds: float) -> list:
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        out += ep.poll(min(left, 0.02))
    return out


@pytest.mark.realtime
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_strangers_datagrams_do_not_redirect_what_we_send(signed):
    key = SigningKey(KEY) if signed else None
    edge = MavEndpoint.connect("udpin:127.0.0.1:0", 255, 190, key)
    vehicle = MavEndpoint.connect(f"udpout:127.0.0.1:{edge.link.local_port}", 1, 1, key)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger.settimeout(0.0)
    try:
        vehicle.send(Heartbeat())
        assert _drain(edge, 0.1) and edge.link.peer[1] == vehicle.link.local_port
        # Random bytes, and even a valid frame: the vehicle is live, so both are foreign.
        for _ in range(200):
            stranger.sendto(os.urandom(20), ("127.0.0.1", edge.link.local_port))
        stranger.sendto(
            MavCodec(1, 1, key).encode(Heartbeat()), ("127.0.0.1", edge.link.local_port)
        )
        vehicle.send(Heartbeat())
        got = _drain(edge, 0.2)
        assert len(got) == 1 and edge.foreign_datagrams == 201
        assert edge.stats.datagrams == 2  # the stranger's were never decoded
        for i in range(20):
            edge.send(SetAttitudeTarget(i, (1.0, 0.0, 0.0, 0.0), 0.5))
        assert len(_drain(vehicle, 0.2)) == 20  # every command reached the vehicle
        with pytest.raises(BlockingIOError):
            stranger.recv(100)  # and none the stranger
    finally:
        stranger.close()
        edge.close()
        vehicle.close()


@pytest.mark.realtime
def test_a_configured_peer_is_sent_to_before_it_speaks_and_others_are_dropped():
    vehicle = MavEndpoint.connect("udpin:127.0.0.1:0", 1, 1)
    vehicle.peer_lock.proof_required = True
    stranger = UdpLink(Endpoint("udpout", "127.0.0.1", 0))
    edge_link = open_link("udpin:127.0.0.1:0", peer=("localhost", vehicle.link.local_port))
    edge = MavEndpoint(edge_link, 255, 190)
    try:
        assert edge.send(Heartbeat())  # no need to hear from the peer first
        assert len(_drain(vehicle, 0.2)) == 1
        stranger.sock.sendto(
            MavCodec(1, 1).encode(Heartbeat()), ("127.0.0.1", edge_link.local_port)
        )
        assert _drain(edge, 0.2) == [] and edge.foreign_datagrams == 1
    finally:
        for ep in (vehicle, edge):
            ep.close()
        stranger.close()


def test_a_configured_peer_on_anything_but_udpin_is_a_one_line_error():
    for conn in ("udpout:127.0.0.1:14999", "tcp:127.0.0.1:14999"):
        with pytest.raises(ConnectionError, match="configured peer is for udpin links only"):
            open_link(conn, peer=("127.0.0.1", 14580))


@pytest.mark.realtime
def test_a_second_bind_on_the_same_port_fails_in_one_line():
    first = open_link("udpin:127.0.0.1:0")
    port = first.local_port
    try:
        with pytest.raises(ConnectionError) as info:
            open_link(f"udpin:127.0.0.1:{port}")
        assert str(info.value) == f"udpin:127.0.0.1:{port}: port already in use by another process"
    finally:
        first.close()
    open_link(f"udpin:127.0.0.1:{port}").close()  # free again once the first is closed


@pytest.mark.realtime
def test_the_cli_refuses_a_port_in_use_with_one_line_and_exit_2():
    held = open_link("udpin:127.0.0.1:0")
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "edgempc.cli", "edge", "--connect",
             f"udpin:127.0.0.1:{held.local_port}"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        held.close()
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "port already in use by another process" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
