"""K vehicles from one edge process: each its own EdgeNode (estimator, mission, MPC state,
handshake, clock sync, log), all stepped by one loop.

The parts of a flight that wait on one vehicle (the handshake before take-off, the settle and
disarm after landing) run on a thread per vehicle: they sleep in their own socket. Each vehicle
is stepped from the moment its own take-off is through (its mission has begun). The flight
itself is one loop on this thread: it waits on all K sockets at once (one select), hands each
vehicle's scheduler (edge_controller/schedulers.py, state_scheduler.py) the calls its own loop
would make, serves the vehicles whose state came in the order their states arrived (so no
vehicle is always last), and does their preparations (the next step's linearisation) only
while no vehicle waits for its step. A vehicle that lands, gives up or goes silent leaves the
loop; the others fly on: one vehicle's loss, blackout or flood moves no other's step.

A vehicle's command is due one period after its state arrived; a later one is a deadline miss,
counted per vehicle (`EdgeResult.deadline_misses`), and its MPC falls back on its previous plan
when the solve itself runs past the period, as one vehicle's edge does.

Clocks: `*_ns` are this process's CLOCK_MONOTONIC.
"""

from __future__ import annotations

import gc
import queue
import selectors
import threading
import time
from collections.abc import Callable, Sequence

from edge_controller.node import EdgeNode, EdgeResult
from runlog.log_turns import LOG_TURN_S, LogTurns


class FleetEdge:
    def __init__(
        self, nodes: Sequence[EdgeNode], clock: Callable[[], int] = time.monotonic_ns
    ) -> None:
        if not nodes:
            raise ValueError("a fleet needs at least one vehicle")
        if any(n.lockstep_delays_s is not None for n in nodes):
            raise ValueError("a fleet flies in real time (lockstep pairs one edge, one vehicle)")
        self.nodes = list(nodes)
        self.clock = clock
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()
        for n in self.nodes:
            n.stop()

    def run(self) -> list[EdgeResult]:
        try:
            for n in self.nodes:  # one after another: each takes the CPU for a while
                n.guarded(n.warmup)
            # What K warm-ups allocated out of the collector's sight too, as the start-up heap
            # before them (edgempc/heap.py): a full collection walks every tracked object.
            gc.collect()
            gc.freeze()
            self._fly(self._take_offs())
        finally:
            for n in self.nodes:
                n.write_result()
        return [n.result for n in self.nodes]

    def _take_offs(self) -> queue.Queue:
        """Every vehicle's take-off on its own thread; each one that took off is put in the
        queue as it does (None when all are done): its mission has begun, so it is stepped
        from then on, not once the slowest handshake is through."""
        ready: queue.Queue = queue.Queue()
        left = [len(self.nodes)]
        lock = threading.Lock()

        def take_off(n: EdgeNode) -> None:
            if n.guarded(n.take_off):
                ready.put(n)
            with lock:
                left[0] -= 1
                if left[0] == 0:
                    ready.put(None)

        for n in self.nodes:
            threading.Thread(target=take_off, args=(n,), daemon=True).start()
        return ready

    def _fly(self, ready: queue.Queue) -> None:
        nodes = list(self.nodes)
        schedulers: dict[EdgeNode, object] = {}
        waiter = _Waiter(nodes)
        landings: list[threading.Thread] = []
        # The newest preparation of each vehicle, oldest first (a newer one replaces it).
        preparations: dict[EdgeNode, Callable[[], object]] = {}
        active: list[EdgeNode] = []
        period_ns: dict[EdgeNode, int] = {}
        logs = LogTurns(n.log for n in nodes)
        # Each vehicle's wake time, as its scheduler set it in its last call: it moves only in
        # `handle` (and `start`), so the loop need not ask all K schedulers on every turn.
        wake_ns: dict[EdgeNode, int] = {}
        taking_off = True
        t_first_ns: int | None = None  # when the first vehicle was stepped
        joined: set[EdgeNode] = set()  # added since the last turn
        while (active or taking_off) and not self._stop.is_set():
            while taking_off:  # the vehicles that took off since: stepped from now on
                try:
                    n = ready.get(timeout=0.0 if active else 0.05)
                except queue.Empty:
                    break
                if n is None:
                    taking_off = False
                    break
                n.ep.on_wait = None  # the loop writes the logs itself (`LogTurns`)
                schedulers[n] = n.scheduler()
                schedulers[n].start()
                period_ns[n] = schedulers[n].period_ns
                wake_ns[n] = schedulers[n].wake_ns
                waiter.add(n)
                active.append(n)
                joined.add(n)  # its take-off may have read a state already: asked on this turn
            if not active:
                continue
            if t_first_ns is None:
                t_first_ns = self.clock()
            now = self.clock()
            # Idle time writes the logs on this thread, LOG_TURN_S at a time between looks at
            # the sockets: a writer thread holding the interpreter when a state comes in
            # would keep it for up to a switch interval (5 ms), a quarter of a period.
            busy = bool(preparations) or logs.write(time.monotonic() + LOG_TURN_S)
            timeout_s = 0.0 if busy or joined else max(0, min(wake_ns.values()) - now) / 1e9
            read = waiter.wait(timeout_s, self.clock) | joined
            joined.clear()
            now = self.clock()
            # Due: a vehicle with a new state (only a read brings one) or past its wake time.
            due = [n for n in active if now >= wake_ns[n] or (n in read and schedulers[n].due(now))]
            due.sort(key=lambda n: n.inbox.pos.t_rx_ns if n.inbox.pos else 0)
            for n in due:
                sent_before = n.result.commands_sent
                done = schedulers[n].handle(self.clock())
                wake_ns[n] = schedulers[n].wake_ns
                # A fallback step stands in for a state that did not come: no state, no deadline.
                on_state = schedulers[n].stepped_on_state
                if n.result.commands_sent > sent_before and n.inbox.pos is not None and on_state:
                    late_ns = self.clock() - n.inbox.pos.t_rx_ns
                    n.result.deadline_misses += late_ns > period_ns[n]
                prepare = schedulers[n].preparation()
                preparations.pop(n, None)
                if prepare is not None:
                    preparations[n] = prepare
                if done is None:
                    continue
                active.remove(n)
                del wake_ns[n]
                waiter.drop(n)
                preparations.pop(n, None)
                if done:  # landed: settle and disarm on its own thread, while the rest fly
                    t = threading.Thread(target=n.guarded, args=(lambda n=n: n.conclude(True),))
                    t.start()
                    landings.append(t)
                else:
                    n.conclude(False)
            if not due and preparations:
                preparations.pop(next(iter(preparations)))()
        if t_first_ns is not None and self.clock() > t_first_ns:
            busy_share = 1.0 - waiter.blocked_ns / (self.clock() - t_first_ns)
            for n in self.nodes:
                n.result.loop_busy = round(min(1.0, max(0.0, busy_share)), 4)
        for n in active:  # stopped
            n.conclude(False)
        for t in landings:
            t.join()


class _Waiter:
    """Waits for the first datagram on any of the vehicles' links, then reads each link that
    has one (their estimators see the states at once)."""

    def __init__(self, nodes: Sequence[EdgeNode]) -> None:
        self._selector = selectors.DefaultSelector()
        self._delaying: list[EdgeNode] = []  # links that hold datagrams back (fault injection)
        self.blocked_ns = 0  # time spent asleep in the select, waiting for input
        for n in nodes:
            if getattr(n.ep.link, "sock", None) is None:
                raise ValueError("a fleet's edge needs UDP links to its vehicles")

    def add(self, node: EdgeNode) -> None:
        self._selector.register(node.ep.link.sock, selectors.EVENT_READ, node)
        if getattr(node.ep.link, "next_release_ns", None) is not None:
            self._delaying.append(node)

    def drop(self, node: EdgeNode) -> None:
        self._selector.unregister(node.ep.link.sock)
        if node in self._delaying:
            self._delaying.remove(node)

    def wait(self, timeout_s: float, clock) -> set[EdgeNode]:
        """The vehicles whose links were read (after up to `timeout_s`)."""
        # A link holding delayed datagrams releases them at their time.
        held = [(n, r) for n in self._delaying if (r := n.ep.link.next_release_ns()) is not None]
        if held:
            timeout_s = min(timeout_s, max(0, min(r for _, r in held) - clock()) / 1e9)
        if timeout_s > 0:
            t0 = clock()
            ready = self._selector.select(timeout_s)
            self.blocked_ns += clock() - t0
        else:
            ready = self._selector.select(0)
        readers = {key.data for key, _ in ready}
        readers.update(n for n, _ in held)
        for n in readers:
            n.inbox.pump(0.0)
        return readers
