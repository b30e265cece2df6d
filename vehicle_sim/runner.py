"""What both vehicle runners (real time, lockstep) share around their core: the endpoint and the
log wired together, stopping, and the end of a run once the edge is gone."""

from __future__ import annotations

import threading

from failsafe.monitor import Mode
from mavlink_bridge.endpoint import MavEndpoint
from runlog.writer import McapLog, NullLog
from vehicle_sim.core import VehicleCore


class Runner:
    """A runner sets `core` and calls `_attach` before it runs."""

    core: VehicleCore

    def _attach(self, endpoint: MavEndpoint, run_log: McapLog | NullLog | None) -> None:
        self.ep = endpoint
        self.log = run_log or NullLog()
        # The log is written while we wait (on our own thread while we spin).
        self.ep.on_wait, self.ep.on_spin = self.log.set_idle, self.log.write_some
        self._stop = threading.Event()
        # Told (SIGUSR1: `edgempc fly` saw the edge process end) that no edge will answer: the
        # failsafe flies on, and the run ends once the vehicle is disarmed (see done()).
        self.edge_gone = threading.Event()

    @property
    def t_sim_s(self) -> float:
        return self.core.t_sim_s

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def done(self) -> bool:
        """Stopped, or disarmed with the edge gone (after the failsafe's LANDED->DISARMED, so
        the log ends with it after an onboard landing)."""
        c = self.core
        gone = self.edge_gone.is_set() and not c.armed and c.fs.mode is Mode.DISARMED
        return self._stop.is_set() or gone
