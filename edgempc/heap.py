"""Before a control loop starts: the start-up heap out of the garbage collector's sight."""

import gc


def freeze_heap() -> None:
    """Move what start-up allocated (modules, solvers: most of the heap) out of the garbage
    collector's sight. Its full collections walk every tracked object and stopped a control
    loop for 30-40 ms a few times per run; afterwards they only see what the loop allocates."""
    gc.collect()
    gc.freeze()
