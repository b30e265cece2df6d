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
real-time spinner would starve the rest of the host. The kernel still bounds what a busy
real-time loop can take: a CPU that real-time threads keep busy is taken from all of them for
some 50 ms once a second, for the ordinary threads (real-time throttling; the fair-share
server in newer kernels).

A real-time loop also keeps the host's CPUs out of their sleep states while it runs
(`hold_cpus_awake`: the PM QoS request that rt-tests' cyclictest makes, a wake-up latency of
0 us). A CPU that idles between states sleeps; on a virtual machine the virtual CPU halts and
its host runs something else there, and the work on the next state starts with cold caches:
every step then costs a good part more (`python -m bench.latency`, d2; `python -m
bench.fleet`, edge busy). The CPUs poll instead while they idle, which costs power, not time:
a task that becomes runnable is run at once.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys

PRIORITIES = ("realtime", "normal")
FIFO_PRIORITY = 10  # low among real-time priorities: interrupt threads run at 50
CPU_LATENCY_QOS = "/dev/cpu_dma_latency"  # Linux PM QoS: held while the file stays open
_held: list[int] = []  # the open request (one per process)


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
    awake = hold_cpus_awake()
    print(f"{who}: control loop at real-time priority (SCHED_FIFO {FIFO_PRIORITY})"
          + ("; CPUs kept out of sleep states" if awake else ""),
          file=sys.stderr, flush=True)  # fmt: skip
    return "realtime"


def cpus_awake() -> bool:
    """Whether this process holds the CPUs out of their sleep states (`hold_cpus_awake`)."""
    return bool(_held)


def hold_cpus_awake(path: str = CPU_LATENCY_QOS) -> bool:
    """Ask for a CPU wake-up latency of 0 us until this process exits (the kernel drops the
    request with the file). True if held; False, quietly, where there is no such file or we
    may not write it (the loop then runs as before)."""
    if _held:
        return True
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError:
        return False
    try:
        os.write(fd, struct.pack("i", 0))
    except OSError:
        os.close(fd)
        return False
    _held.append(fd)
    return True


def add_priority_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--priority", choices=PRIORITIES, default="realtime",
        help="the control loop's thread at real-time priority (SCHED_FIFO) where the OS "
        "permits (realtime, the default; lockstep always runs at normal) or at normal priority",
    )  # fmt: skip
