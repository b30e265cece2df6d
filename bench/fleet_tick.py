"""What one physics tick of a K-vehicle process costs (vehicle_sim/fleet_tick.py), a vehicle's
own step only when something is due for it (chosen) against every vehicle's on every tick.

    python -m bench.fleet_tick [--ks 1,10,25,40] [--seconds 2]

K vehicles in steady flight on the edge's commands (no socket: what would be sent is dropped,
log records are queued as a run log queues them). Per K three cases:

  idle     the ticks with nothing due for any vehicle (streams all on one tick of the period)
  states   the tick that sends all K states (the same fleet)
  flight   every tick of a flight second as `edgempc vehicle --vehicles K` flies it: streams
           spread over the period, each vehicle's 50 Hz command handled between ticks, the
           truth records at 100 Hz (the handling counts)

Medians and p99 in microseconds per tick, the ratio every / due, and the core fraction a
second of flight costs at the physics rate (mean tick x rate). The two ways alternate second
by second, so that the machine's changes of speed fall on both.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time

import numpy as np

from edgempc.vehicle_cmd import stagger_streams
from failsafe.monitor import FailsafeConfig, Mode
from mavlink_bridge import messages as mm
from mavlink_bridge.messages import CommandLong, Inbound, SetAttitudeTarget
from vehicle_sim.core import VehicleCore
from vehicle_sim.fleet_tick import FleetTick
from vehicle_sim.settings import VehicleConfig

ARM = CommandLong(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0))
LEVEL = (1.0, 0.0, 0.0, 0.0)


class _Queue:
    """A run log's queue, without the writer (its cost comes on idle time, either way)."""

    def __init__(self) -> None:
        self.q: collections.deque = collections.deque(maxlen=10_000)

    def log(self, topic, payload, publish_time_ns, schema=None) -> None:
        self.q.append((topic, payload, publish_time_ns, time.time_ns(), schema))


class _Member:
    def __init__(self, core: VehicleCore) -> None:
        self.core = core

    def _send_state(self, msgs) -> None:
        pass

    def _after_tick(self, out) -> None:
        if out.counters_due:
            self.core.log_counters({})


class _Flight:
    """K vehicles brought into steady flight, then flown a tick at a time."""

    def __init__(self, k: int, lazy: bool, spread: bool) -> None:
        cores = [
            VehicleCore(VehicleConfig(seed=i + 1), FailsafeConfig(), log_sink=_Queue())
            for i in range(k)
        ]
        if spread:
            stagger_streams(cores)
        self.fleet = FleetTick([_Member(c) for c in cores], lazy)
        self.per = round(cores[0].p.physics_rate_hz / 50.0)  # ticks per command
        for i in range(k):
            self._handle(i, ARM)
        rate = int(cores[0].p.physics_rate_hz)
        for j in range(2 * rate):  # take-off: a climb, then 1.5 s on hover thrust
            self.step(commands=True, climb=0.1 if j < rate // 2 else 0.0)
        assert all(c.fs.mode is Mode.EDGE and not c.landed for c in cores)

    def _handle(self, i: int, msg) -> None:
        core = self.fleet.sync(i)
        core.handle(core.t_sim_s + 1e-4, Inbound(msg, 255, 191, t_rx_ns=0))
        self.fleet.handled(i)

    def step(self, commands: bool, climb: float = 0.0) -> None:
        """Each vehicle's command on its own tick of the command period, then one tick."""
        fleet = self.fleet
        if commands:
            n = len(fleet.cores)
            for i in range(n):
                if (fleet.k - (i * self.per) // n) % self.per == 0:
                    core = fleet.sync(i)
                    stamp = int(round(core.t_sim_s * 1000))
                    self._handle(i, SetAttitudeTarget(stamp, LEVEL, core.p.hover_thrust + climb))
        fleet.tick()


def _timed(flight: _Flight, ticks: int, commands: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per tick: its cost (us) and whether a state went out on it."""
    us, states = np.empty(ticks), np.empty(ticks, dtype=bool)
    fleet = flight.fleet
    for j in range(ticks):
        state = fleet.state_next()
        t = time.perf_counter()
        flight.step(commands)
        us[j] = (time.perf_counter() - t) * 1e6
        states[j] = state
    return us, states


def rows(k: int, seconds: float) -> list[tuple]:
    out = []
    rate = 1200
    for spread in (False, True):
        flights = {lazy: _Flight(k, lazy, spread) for lazy in (True, False)}
        rate = int(flights[True].fleet.cores[0].p.physics_rate_hz)
        got: dict = {True: ([], []), False: ([], [])}
        for _ in range(max(1, int(seconds))):
            for lazy in (True, False):  # in turn: the machine's changes of speed fall on both
                if not spread:  # idle / states: no command in the 0.2 s looked at
                    for _ in range(flights[lazy].per):
                        flights[lazy].step(commands=True)
                us, st = _timed(flights[lazy], rate // 5 if not spread else rate, spread)
                got[lazy][0].append(us)
                got[lazy][1].append(st)
        for lazy in (True, False):
            got[lazy] = tuple(np.concatenate(a) for a in got[lazy])
        if spread:
            out.append((k, "flight", got[True][0], got[False][0], rate))
        else:
            for case, pick in (("idle", False), ("states", True)):
                a = got[True][0][got[True][1] == pick]
                b = got[False][0][got[False][1] == pick]
                out.append((k, case, a, b, rate))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.fleet_tick", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--ks", default="1,10,25,40")
    ap.add_argument("--seconds", type=float, default=2.0, help="flight seconds timed per way")
    args = ap.parse_args(argv)
    table = []
    for k in (int(v) for v in args.ks.split(",")):
        print(f"K = {k} ...", file=sys.stderr, flush=True)
        table += rows(k, args.seconds)
    print(f"{'K':>3} {'case':<7} {'due p50':>8} {'p99':>8}   {'every p50':>9} {'p99':>8} "
          f"{'ratio':>6}   {'core due':>8} {'every':>6}")  # fmt: skip
    for k, case, a, b, rate in table:
        ratio = np.median(b) / np.median(a)
        core = f"{np.mean(a) * rate / 1e6:>8.2f} {np.mean(b) * rate / 1e6:>6.2f}"
        print(
            f"{k:>3} {case:<7} {np.median(a):>8.1f} {np.percentile(a, 99):>8.1f}   "
            f"{np.median(b):>9.1f} {np.percentile(b, 99):>8.1f} {ratio:>5.1f}x   "
            + (core if case == "flight" else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
