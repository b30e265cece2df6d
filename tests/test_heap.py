"""Before a control loop: the start-up heap frozen, full collections stopped (edgempc/heap.py)."""

from __future__ import annotations

import gc

from edgempc.heap import NO_FULL_COLLECTIONS, freeze_heap


def test_after_freeze_heap_the_young_generations_are_collected_and_no_full_collection_runs():
    before = gc.get_threshold()
    started: list[int] = []

    def note(phase: str, info: dict) -> None:
        if phase == "start":
            started.append(info["generation"])

    try:
        freeze_heap()
        assert gc.get_threshold()[2] == NO_FULL_COLLECTIONS
        assert gc.get_threshold()[:2] == before[:2]
        gc.callbacks.append(note)
        kept = []  # what a flight keeps alive: it reaches the oldest generation
        for i in range(300_000):  # cycles: garbage only the collector frees
            cycle: list = []
            cycle.append(cycle)
            if i % 4 == 0:
                kept.append(cycle)
        assert 0 in started and 1 in started  # short-lived cycles are still freed
        assert 2 not in started  # but no collection walks the whole heap
    finally:
        if note in gc.callbacks:
            gc.callbacks.remove(note)
        kept = None
        gc.set_threshold(*before)
        gc.unfreeze()
