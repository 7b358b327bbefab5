"""driftnav: ocean-current estimation from surfacing drifts (GP-EM) and current-compensated steering."""

import os

# One BLAS thread unless the user chose otherwise: the GP's matrices (~1000 x 1000) gain nothing
# from threads, which on a small companion computer only fight the event loop for the cores
# (measured on 2 busy cores: a threaded update 130 ms, single-threaded 2 ms), and threaded BLAS
# rounds differently from run to run. Must happen before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from agent.estimation.estimator import CurrentEstimator, DacEstimator
from agent.core.records import Cycle, CycleResult

__all__ = ["CurrentEstimator", "DacEstimator", "Cycle", "CycleResult"]
