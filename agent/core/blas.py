"""One BLAS thread unless the user chose otherwise, for every process driftnav starts.

The GP's matrices (~1000 x 1000) gain nothing from threads, which on a small companion computer
only fight the event loop for the cores (measured on 2 busy cores: a threaded update 130 ms,
single-threaded 2 ms), and threaded BLAS rounds differently from run to run. BLAS reads these
variables once, when numpy first loads: entry points (the CLI, the simulator, the benches, the
test suite) call `one_blas_thread()` before anything imports numpy.
"""

from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """Set each BLAS thread-count variable to 1 where the environment does not set it."""
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
