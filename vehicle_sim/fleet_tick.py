"""One physics tick of the K vehicles a real-time process flies (vehicle_sim/realtime.py), at a
cost that does not grow with K on the ticks where nothing is due for a vehicle.

The physics of all K is one compiled call (vehicle_sim/batch_step.py). A vehicle's own Python
(its core's step: decisions, streams, records) runs only on the ticks it has something due:
a stream or the 1 Hz counters (`VehicleCore.next_emit_tick`), a message handled since the last
tick (`handled`), a decision (anything but flying the edge's commands steadily in the air,
`VehicleCore.steady`), the failsafe's next deadline (`VehicleCore.steady_until`), the fence's
margin, a touch of the ground. A vehicle resting on the ground (`VehicleCore.resting`) whose
last step changed nothing is not stepped until something is due either. On the other ticks
its truth state lives in the batch's row, and
its clock, step count and busy time catch up when it is next looked at (`sync`); the truth
record and the hover-thrust sample, due for every vehicle on the same ticks, are taken from
the row without the rest of the step.

What each vehicle sends, logs and flies is what stepping every core on every tick gives
(`lazy=False`, kept to compare against: a test holds the two equal, bit for bit).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from failsafe.hold_controller import HOVER_EST_EVERY
from mavlink_bridge.messages import Message
from vehicle_sim import dynamics
from vehicle_sim.batch_step import BatchStep
from vehicle_sim.core import StepOutput, VehicleCore

# The fence test on the rows is this much stricter than the core's own (`point_well_inside`,
# 1 um): numpy's hypot and math's may round apart, so a row on the margin is decided.
FENCE_MARGIN_M = 2e-6


class Member(Protocol):
    """A vehicle of the fleet: its core, and where what it emits goes (its endpoint)."""

    core: VehicleCore

    def _send_state(self, msgs: list[Message]) -> None: ...

    def _after_tick(self, out: StepOutput) -> None: ...


class FleetTick:
    """`tick()` steps every member one physics tick; `sync(i)` brings core i up to date
    before anything else reads it (a message to handle, the end of the run)."""

    def __init__(self, members: Sequence[Member], lazy: bool = True) -> None:
        self.members = list(members)
        self.cores = [m.core for m in self.members]
        ticks = {c.step_index for c in self.cores}
        if len(ticks) != 1:
            raise ValueError("vehicles ticked together need one tick count")
        self.k = ticks.pop()  # ticks done (every vehicle's step_index once synced)
        self.lazy = lazy
        self.batch = BatchStep([c.p for c in self.cores])
        n = len(self.cores)
        for i, c in enumerate(self.cores):
            self.batch.x[i] = c.state  # row i: vehicle i's truth state, always
        self.index = {id(m): i for i, m in enumerate(self.members)}
        self._synced = [self.k] * n  # the tick each core's own clock and state are at
        self._busy0 = [c.busy_ns for c in self.cores]
        self.busy_ns = 0  # each vehicle's share of the wall time spent ticking so far
        # The tick (its number after the step) that next runs core i's own step (0: the next).
        self.touch_at = np.zeros(n, dtype=np.int64)
        self.truth_at = np.zeros(n, dtype=np.int64)
        self.state_at = np.zeros(n, dtype=np.int64)
        self.resting = np.zeros(n, dtype=bool)  # its last step was its own fixed point
        # Rows that cannot be skipped on the next tick whatever their schedule: outside their
        # fence's margin, or not yet looked at (and not resting).
        self._unsafe = np.ones(n, dtype=bool)
        # At most the earliest of touch_at / truth_at / state_at (lowered as they are set,
        # made exact when reached): most ticks need no look at the arrays.
        self._soonest = {"touch": 0, "truth": 0, "state": 0}
        self._home = np.array([c.home_ned for c in self.cores], dtype=float)
        fences: dict = {}
        for i, c in enumerate(self.cores):
            fences.setdefault(c.fs_cfg.geofence, []).append(i)
        self._fences = [(f, np.array(idx)) for f, idx in fences.items()]
        self._n_resting = 0
        self._gusty = [i for i, c in enumerate(self.cores) if not c.wind.calm]
        self.looked_at: list[int] = []  # the vehicles whose own step ran on the last tick

    def sync(self, i: int) -> VehicleCore:
        """Core i with its clock, step count, state and busy time at the fleet's tick."""
        c = self.cores[i]
        if self._synced[i] != self.k:
            c.counters.steps += self.k - c.step_index
            c.step_index = self.k
            c.state = self.batch.x[i].copy()
            self._synced[i] = self.k
        c.busy_ns = self._busy0[i] + self.busy_ns
        return c

    def sync_all(self) -> None:
        for i in range(len(self.cores)):
            self.sync(i)

    def handled(self, i: int) -> None:
        """Core i (synced) handled a message: its own step runs on the next tick."""
        self.batch.x[i] = self.cores[i].state
        self.touch_at[i] = 0
        self._soonest["touch"] = 0

    def state_next(self) -> bool:
        """Whether the next tick sends a state (the loop wakes on time for it)."""
        if self.lazy:
            return self._reached("state", self.state_at, self.k + 1)
        return any(c.state_due(c.step_index + 1) for c in self.cores)

    def add_busy(self, ns_per_vehicle: int) -> None:
        """Each vehicle's share of a tick's wall time (SYS_STATUS load; a core sees it synced)."""
        self.busy_ns += ns_per_vehicle

    def tick(self) -> None:
        b, cores, k = self.batch, self.cores, self.k
        x, resting = b.x, self.resting
        if self.lazy:
            due = self._unsafe
            if self._reached("touch", self.touch_at, k + 1):
                due = due | (self.touch_at <= k + 1)
            full = np.flatnonzero(due).tolist()
        else:
            due, full = None, list(range(len(cores)))
        winds, before = {}, {}
        unpacked = b.unpacked
        for i in full:
            c = self.sync(i)
            if due is not None and c.resting():  # what the step must leave as it is
                before[i] = (c.fs, c.state, unpacked[i])
            applied, winds[i] = c.begin_step()
            x[i] = c.state
            if unpacked[i] != applied:  # a steady step flies the command it flew last
                qc, thrust = dynamics.unpack_cmd(applied)
                b.cmds[i, :4] = qc
                b.cmds[i, 4] = thrust
                unpacked[i] = applied
            b.winds[i] = winds[i]
        for i in self._gusty:  # the others' wind is their mean, in their row already
            if due is not None and not due[i]:
                b.winds[i] = cores[i].wind.step(cores[i].dt_s)
        flown = b.run()
        if due is not None:
            # Not looked at, so steady in the air (or resting); a flying row that touched the
            # ground (or came out not finite) is stepped by the core, with the contact rules.
            air = (x[:, dynamics.PZ] < 0.0) & (flown[:, dynamics.PZ] <= 0.0)
            air &= np.isfinite(flown.sum(axis=1))  # a NaN or an inf anywhere in the row
            for i in np.flatnonzero(~(air | due | resting)).tolist():
                self.sync(i)
                winds[i] = b.winds[i].copy()
                full.append(i)
            if self._n_resting:  # a resting row stays as it is (the batch flew it regardless)
                np.copyto(x, flown, where=~resting[:, None])
            else:
                x[:] = flown
        self.k = k + 1
        for i in full:  # every state out first: what the edges wait for
            c = cores[i]
            c.finish_physics(winds[i], flown[i])
            x[i] = c.state
            self.members[i]._send_state(c.state_messages(c.step_index))
        for i in full:
            c = cores[i]
            self.members[i]._after_tick(c.emit_after_state(c.step_index))
            self._synced[i] = self.k
            if due is not None:
                was = before.get(i)
                rests = (
                    was is not None
                    and c.resting()
                    and c.fs is was[0]
                    and unpacked[i] == was[2]
                    and np.array_equal(c.state, was[1])
                )
                if rests != resting[i]:
                    resting[i] = rests
                    self._n_resting += 1 if rests else -1
                self._plan(i)
        self.looked_at = full
        if due is not None:
            # The next tick's fence test on the states it starts from (a resting or grounded
            # vehicle's own rules look at its fence: it is not skipped for the air alone).
            self._unsafe = ~(self._inside(x) | resting)
            self._rows_due(due, full)

    def _plan(self, i: int) -> None:
        """When core i (just stepped) next needs its own step, state and truth record."""
        c, k = self.cores[i], self.k
        emit, state, truth = c.due_ticks(k)
        touch = emit if self.resting[i] else min(emit, c.steady_until() + 1)
        self.touch_at[i], self.state_at[i], self.truth_at[i] = touch, state, truth
        soon = self._soonest
        soon["touch"], soon["state"] = min(soon["touch"], touch), min(soon["state"], state)
        soon["truth"] = min(soon["truth"], truth)
        self._home[i] = c.home_ned

    def _reached(self, key: str, ticks: np.ndarray, k: int) -> bool:
        """Whether any of `ticks` is at or before tick k (the earliest kept up to date)."""
        if k < self._soonest[key]:
            return False
        self._soonest[key] = int(ticks.min())
        return k >= self._soonest[key]

    def _rows_due(self, due: np.ndarray, full: list[int]) -> None:
        """The truth records and hover samples of the vehicles not looked at."""
        k, x = self.k, self.batch.x
        hover = k % HOVER_EST_EVERY == 0
        truth = self._reached("truth", self.truth_at, k)
        if not (hover or truth):
            return
        rest = ~due
        rest[full] = False
        if hover:  # first: the truth record carries the estimate
            for i in np.flatnonzero(rest).tolist():
                self.cores[i].sample_hover(k, x[i], self.cores[i].landed)
        if truth:
            for i in np.flatnonzero(rest & (self.truth_at <= k)).tolist():
                c = self.sync(i)
                c.log_truth(c.truth_snapshot())
                self.truth_at[i] = t = c.next_truth_tick(k)
                self._soonest["truth"] = min(self._soonest["truth"], t)

    def _inside(self, x: np.ndarray) -> np.ndarray:
        """Rows well inside their vehicle's fence (the core's test, with FENCE_MARGIN_M more)."""
        rel = x[:, dynamics.POS] - self._home
        if len(self._fences) == 1:
            return self._fences[0][0].well_inside(rel, FENCE_MARGIN_M)
        ok = np.empty(len(x), dtype=bool)
        for fence, idx in self._fences:
            ok[idx] = fence.well_inside(rel[idx], FENCE_MARGIN_M)
        return ok
