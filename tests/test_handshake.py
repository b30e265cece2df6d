"""The PX4 handshake: a disarm refused in the air is asked again after idling (real time), a
vehicle that stays silent or keeps refusing is an error; a command whose ACKs are all lost is
done once the HEARTBEAT shows its effect."""

from __future__ import annotations

import threading

import pytest

from edge_controller import handshake as hs
from edge_controller.handshake import CommandRefused, EdgeError, Handshake
from edge_controller.settings import ControllerConfig
from mavlink_bridge.messages import MAV_CMD_DO_SET_MODE, Heartbeat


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
