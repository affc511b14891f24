"""cfdeploy: run learned controllers in one fixed-rate loop, in simulation and in flight, and measure them."""

import os

# One BLAS thread, set before numpy and scipy load them (a process that loaded them already keeps its own setting; a
# user's OPENBLAS_NUM_THREADS wins). Every matrix here is a few states across: OpenBLAS's worker threads only add a
# hand-off (scipy's expm of a 5x5 matrix: 1.2 ms with a worker, 0.05 ms without), and a real-time loop that waits on
# a worker at normal priority stalls whenever other work holds the CPUs (docs/loop.md).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
