"""fabloop: the composition root (CLI, demo, benchmarks) over optimizer, sim, service and workers.

Importing this package pins the numeric libraries to one BLAS/OpenMP thread before numpy is loaded:
on our 2-core machines a GP fit ran 5x slower with two BLAS threads competing with the other processes.
"""

from fabloop._threads import pin_threads

pin_threads()

__version__ = "0.1.0"
