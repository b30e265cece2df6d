"""edgempc: an NMPC on an edge computer flying a quadrotor over MAVLink.

One BLAS thread per process, set before anything imports numpy: the matrices here are at most
a few dozen wide, too small for BLAS to split, yet each of OpenBLAS's idle workers spins after
a call: in an edge flying at 50 Hz it took a large part of a core, on whichever CPU was free
(the vehicle's, when pinned apart). Set in the environment, the variables win.
"""

import os

for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
