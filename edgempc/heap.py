"""Before a control loop starts: the start-up heap out of the garbage collector's sight."""

import gc


def freeze_heap() -> None:
    """Move what start-up allocated (modules, solvers: most of the heap) out of the garbage
    collector's sight. Its full collections walk every tracked object, which can stop a control
    loop for longer than a control period; afterwards they only see what the loop allocates."""
    gc.collect()
    gc.freeze()
