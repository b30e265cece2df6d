"""The PX4 handshake's disarm: a refusal in the air is asked again after idling (real time), a
vehicle that stays silent or keeps refusing is an error."""

from __future__ import annotations

import threading

import pytest

from edge_controller import handshake as hs
from edge_controller.handshake import CommandRefused, EdgeError, Handshake
from edge_controller.settings import ControllerConfig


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
