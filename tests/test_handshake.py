"""The PX4 handshake: a disarm refused in the air is asked again after idling (real time), a
vehicle that stays silent or keeps refusing is an error; a command whose ACKs are all lost is
done once the HEARTBEAT shows its effect."""

from __future__ import annotations

import threading

import pytest

from edge_controller import handshake as hs
from edge_controller.handshake import CommandRefused, EdgeError, Handshake
from edge_controller.settings import ControllerConfig
from mavlink_bridge.messages import (
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MSG_ID_ATTITUDE,
    MSG_ID_ATTITUDE_TARGET,
    MSG_ID_LOCAL_POSITION_NED,
    Heartbeat,
)


def scripted(monkeypatch, answers, lockstep=False):
    """A handshake whose disarm commands get `answers` in turn (None = accepted)."""
    h = Handshake(ControllerConfig(), None, None, None, threading.Event(), lockstep, print)
    idled, asked = [], []

    def command(*args, **kwargs):
        asked.append(args[2])
        answer = answers[len(asked) - 1]
        if answer is not None:
            raise answer

    monkeypatch.setattr(h, "command", command)
    monkeypatch.setattr(h, "_idle_for", idled.append)
    return h, idled, asked


def test_a_disarm_refused_in_the_air_is_asked_again_after_idling(monkeypatch):
    refused = CommandRefused("disarming refused by the vehicle: DENIED")
    h, idled, asked = scripted(monkeypatch, [refused, refused, None])
    h.settle_and_disarm()
    assert asked == ["disarming"] * 3
    assert idled == [hs.SETTLE_S, hs.DISARM_RETRY_S, hs.DISARM_RETRY_S]


def test_a_vehicle_that_keeps_refusing_is_an_error_after_the_last_try(monkeypatch):
    refused = CommandRefused("disarming refused by the vehicle: DENIED")
    h, idled, asked = scripted(monkeypatch, [refused] * hs.DISARM_TRIES)
    with pytest.raises(CommandRefused):
        h.settle_and_disarm()
    assert len(asked) == hs.DISARM_TRIES


def test_silence_is_not_retried(monkeypatch):
    h, idled, asked = scripted(monkeypatch, [EdgeError("disarming: no COMMAND_ACK after 5 tries")])
    with pytest.raises(EdgeError, match="no COMMAND_ACK"):
        h.settle_and_disarm()
    assert asked == ["disarming"]


def _stream_requests(monkeypatch, refuse: str | None = None):
    """The (message id, interval us) each SET_MESSAGE_INTERVAL of request_state_stream asks;
    the one whose description starts with `refuse` gets no ACK."""
    said: list[str] = []
    h = Handshake(ControllerConfig(), None, None, None, threading.Event(), False, said.append)
    asked = []

    def command(cmd, params, what, **kwargs):
        assert cmd == MAV_CMD_SET_MESSAGE_INTERVAL
        asked.append((int(params[0]), params[1]))
        if refuse is not None and what.startswith(refuse):
            raise EdgeError(f"{what}: no COMMAND_ACK after 12 tries")

    monkeypatch.setattr(h, "command", command)
    return h, asked, said


def test_the_state_streams_at_the_control_rate_and_the_echo_slowed(monkeypatch):
    h, asked, _ = _stream_requests(monkeypatch)
    h.request_state_stream(100.0)
    assert asked == [
        (MSG_ID_LOCAL_POSITION_NED, 10_000.0),
        (MSG_ID_ATTITUDE, 10_000.0),
        (MSG_ID_ATTITUDE_TARGET, 1e6 / hs.ECHO_RATE_HZ),
    ]


def test_an_echo_rate_not_taken_is_said_and_flown_with(monkeypatch):
    h, asked, said = _stream_requests(monkeypatch, refuse="ATTITUDE_TARGET")
    h.request_state_stream(50.0)
    assert len(asked) == 3 and any("ATTITUDE_TARGET stays" in line for line in said)
    h, _, _ = _stream_requests(monkeypatch, refuse="ATTITUDE ")  # the state's own: an error
    with pytest.raises(EdgeError, match="ATTITUDE at 50 Hz"):
        h.request_state_stream(50.0)


class _LossyLink:
    """Every ACK lost; the vehicle's HEARTBEAT shows `mode_after` once `heard_after` commands
    came through. A clock that moves with each wait."""

    def __init__(self, heard_after: int, mode_after: int) -> None:
        self.now_ns, self.sent = 0, []
        self.acks: list = []
        self.heartbeat, self.heartbeat_rx_ns = Heartbeat(), 0
        self.heard_after, self.mode_after = heard_after, mode_after

    def clock(self) -> int:
        return self.now_ns

    def send(self, msg) -> None:
        self.sent.append(msg)

    def pump(self, timeout_s: float) -> None:
        self.now_ns += int(timeout_s * 1e9)
        if len(self.sent) >= self.heard_after:
            self.heartbeat = Heartbeat(custom_mode=self.mode_after << 16)
            self.heartbeat_rx_ns = self.now_ns

    def signing_problem(self) -> None:
        return None


def _lossy_handshake(link: _LossyLink) -> Handshake:
    return Handshake(
        ControllerConfig(), link, link, None, threading.Event(), False, print, clock=link.clock
    )


def test_a_mode_change_whose_acks_are_all_lost_is_confirmed_by_the_heartbeat():
    """The third DO_SET_MODE got through, none of the ACKs did: the HEARTBEAT in OFFBOARD after
    it ends the wait, at the third try, not an error after the fifth."""
    link = _LossyLink(heard_after=3, mode_after=hs.PX4_MAIN_MODE_OFFBOARD)
    h = _lossy_handshake(link)
    h.command(
        MAV_CMD_DO_SET_MODE, (1.0, float(hs.PX4_MAIN_MODE_OFFBOARD), 0, 0, 0, 0, 0), "OFFBOARD",
        confirmed_by=lambda hb: hs.px4_main_mode(hb.custom_mode) == hs.PX4_MAIN_MODE_OFFBOARD,
    )  # fmt: skip
    assert len(link.sent) == 3
    # Without a confirming HEARTBEAT (another mode shown), every try runs out: an error.
    link = _LossyLink(heard_after=1, mode_after=0)
    with pytest.raises(EdgeError, match="no COMMAND_ACK after 5 tries"):
        _lossy_handshake(link).command(
            MAV_CMD_DO_SET_MODE, (1.0, 6.0, 0, 0, 0, 0, 0), "OFFBOARD",
            confirmed_by=lambda hb: hs.px4_main_mode(hb.custom_mode) == hs.PX4_MAIN_MODE_OFFBOARD,
        )  # fmt: skip
    assert len(link.sent) == 5
