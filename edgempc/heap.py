"""Before a control loop starts: the start-up heap out of the garbage collector's sight, and no
full collections while it flies."""

import gc

# Full (generation 2) collections only after this many collections of generation 1: never, in
# a flight. A full collection walks every tracked object not frozen; in a fleet's processes,
# with what the flight keeps alive, that took 13-35 ms, a whole control period, and it stalled
# all the vehicles at once (generations 0 and 1 stay automatic: well under a period).
NO_FULL_COLLECTIONS = 1_000_000_000


def freeze_heap() -> None:
    """Move what start-up allocated (modules, solvers: most of the heap) out of the garbage
    collector's sight, and stop its full collections: the young generations are still
    collected, so short-lived cycles are freed; one that outlives two collections stays until
    the process ends (the flight's own objects live that long anyway)."""
    gc.collect()
    gc.freeze()
    young, middle, _ = gc.get_threshold()
    gc.set_threshold(young, middle, NO_FULL_COLLECTIONS)
