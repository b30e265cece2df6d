"""The control loop's scheduling priority: real time (SCHED_FIFO) where the OS permits it.

A loop that sleeps most of a period must run the moment its state (or its tick) is due. At
normal priority the kernel may first finish a time slice of whatever else is runnable on
that CPU, and the command leaves late: on this project's 2-core host that was most of the
state schedule's L_total tail (`python -m bench.latency`). As flight stacks do (PX4's
threads, ROS 2 executors on a real-time kernel), the loop's thread runs under SCHED_FIFO at a
low real-time priority: above every ordinary task, below the kernel's interrupt threads.

Only the calling thread (the loop) and the threads it starts afterwards get it: a log writer
started before stays at normal priority, so it never keeps the loop from its CPU. Lockstep
runs stay at normal priority: their two processes spin while they wait for each other, and a
real-time spinner would starve the rest of the host. The kernel's real-time throttling (95 %
of each second by default) still bounds what a busy real-time loop can take.
"""

from __future__ import annotations

import argparse
import os
import sys

PRIORITIES = ("realtime", "normal")
FIFO_PRIORITY = 10  # low among real-time priorities: interrupt threads run at 50


def apply(mode: str, who: str, lockstep: bool = False) -> str:
    """Put the calling thread under SCHED_FIFO when `mode` is realtime (and not `lockstep`);
    says in one line on stderr what it got. Returns "realtime" or "normal"."""
    if mode not in PRIORITIES:
        raise ValueError(f"priority must be one of {PRIORITIES}, got {mode!r}")
    if mode == "normal" or lockstep:
        return "normal"
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        print(f"{who}: no real-time scheduling on this OS; normal priority", file=sys.stderr)
        return "normal"
    try:
        setter(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
    except OSError as exc:  # no CAP_SYS_NICE and RLIMIT_RTPRIO below it: an ordinary user
        reason = exc.strerror or type(exc).__name__
        print(
            f"{who}: real-time priority not permitted ({reason}); normal priority "
            "(give the user CAP_SYS_NICE or an rtprio limit, or pass --priority normal)",
            file=sys.stderr,
            flush=True,
        )
        return "normal"
    print(f"{who}: control loop at real-time priority (SCHED_FIFO {FIFO_PRIORITY})",
          file=sys.stderr, flush=True)  # fmt: skip
    return "realtime"


def add_priority_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--priority", choices=PRIORITIES, default="realtime",
        help="the control loop's thread at real-time priority (SCHED_FIFO) where the OS "
        "permits (realtime, the default; lockstep always runs at normal) or at normal priority",
    )  # fmt: skip
