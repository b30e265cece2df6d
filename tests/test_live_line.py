"""The live progress line: once a second at most, in place, on a terminal only."""

from __future__ import annotations

import io

from edge_controller.live_line import LiveLine, format_line, px4_mode_name


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_line_is_rewritten_in_place_about_once_a_second_on_a_terminal():
    out = Tty()
    line = LiveLine(out)
    for k in range(100):  # 2.5 s of steps at 40 Hz
        line.update(k * 25_000_000, k * 0.025, 20.0, "trajectory", 0.05, 1.0 + (k == 50) * 9,
                    "OFFBOARD")  # fmt: skip
    line.end()
    text = out.getvalue()
    assert text.count("\r") == 3 and text.endswith("\n")  # at 0, 1 and 2 s
    last = text.rstrip("\n").split("\r")[-1]
    assert "t=   2.0 of 20.0 s" in last and "trajectory" in last and "OFFBOARD" in last
    assert "solve p99 " in last and "error 0.050 m" in last


def test_nothing_is_written_when_the_stream_is_not_a_terminal():
    out = io.StringIO()
    line = LiveLine(out)
    line.update(0, 1.0, 20.0, "trajectory", 0.1, 1.0, "OFFBOARD")
    line.end()
    assert out.getvalue() == "" and not line.enabled


def test_px4_modes_are_named_as_px4_names_them():
    assert px4_mode_name(6 << 16) == "OFFBOARD"
    assert px4_mode_name((4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert px4_mode_name(None) == "?"
    assert "p99  9.90 ms" in format_line(1.0, 2.0, "trajectory", 0.1, 9.9, "x")


def test_a_message_clears_the_line_and_it_is_drawn_again_below():
    out = Tty()
    line = LiveLine(out)
    line.update(0, 1.0, 20.0, "trajectory", 0.1, 1.0, "OFFBOARD")
    line.clear()
    out.write("vehicle: EDGE->HOLD\n")
    line.update(1_000_000, 1.1, 20.0, "trajectory", 0.1, 1.0, "AUTO.LOITER")  # redrawn at once
    assert out.getvalue().endswith("vehicle: EDGE->HOLD\n\r" + out.getvalue().split("\r")[-1])
    assert "AUTO.LOITER" in out.getvalue().split("\n")[-1]
