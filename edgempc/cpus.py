"""Which CPU a process runs on: the edge and the vehicle each on its own, when one host runs both.

The edge sleeps most of a period and must wake the moment a state arrives. When the scheduler
has put the vehicle's process on the edge's CPU meanwhile, the wake-up waits for it: on a
2-core host that is most of the state schedule's L_total tail (`python -m bench.latency`).
Lockstep's two processes take turns and spin while they wait: moved between CPUs and preempted
by each other's threads, they make slow periods that are a large part of a run's wall time
(`python -m bench.lockstep --processes two`). So `fly` pins its edge to the last CPU it may use
and its vehicle to the first, from their start (every thread they start inherits it; `fly
--cpus shared` leaves both to the scheduler), and `edgempc edge|vehicle --cpu N` pins one
process by hand.
"""

from __future__ import annotations

import argparse
import contextlib
import os

from configs.loader import ConfigError

CPU_MODES = ("pinned", "shared")


def allowed() -> list[int]:
    """The CPUs this process may run on (all of them where the OS has no affinity)."""
    getter = getattr(os, "sched_getaffinity", None)
    return sorted(getter(0)) if getter else []


def pin(cpu: int | None) -> None:
    """Run this process on `cpu` only (None: as is): its threads so far, which an import may
    have started (a native library's workers), and those it starts from now on. A CPU it may
    not use is a ConfigError naming the ones it may."""
    if cpu is None:
        return
    cpus = allowed()
    if cpu not in cpus or not hasattr(os, "sched_setaffinity"):
        have = ", ".join(map(str, cpus)) or "none known"
        raise ConfigError(f"--cpu {cpu}: not a CPU this process may run on ({have})")
    os.sched_setaffinity(0, {cpu})
    for tid in _threads():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(tid, {cpu})


def _threads() -> list[int]:
    """This process's threads' ids (Linux: /proc/self/task; elsewhere none known)."""
    try:
        return [int(name) for name in os.listdir("/proc/self/task")]
    except OSError:
        return []


def pair(mode: str) -> tuple[int | None, int | None]:
    """(edge CPU, vehicle CPU) for `fly`'s two processes: the last and the first CPU when
    pinned and there are two or more, else (None, None)."""
    cpus = allowed()
    if mode != "pinned" or len(cpus) < 2:
        return None, None
    return cpus[-1], cpus[0]


def add_cpu_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cpu", type=int, metavar="N",
        help="run this process on CPU N only (default: wherever the scheduler puts it)",
    )  # fmt: skip


def add_cpus_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cpus", choices=CPU_MODES, default="pinned",
        help="the edge and the vehicle process on a CPU each (pinned, the default, where the "
        "host has two or more) or wherever the scheduler puts them (shared)",
    )  # fmt: skip
