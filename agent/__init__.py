"""driftnav: ocean-current estimation from surfacing drifts (GP-EM) and current-compensated steering."""

from .estimator import CurrentEstimator, DacEstimator
from .types import Cycle, CycleResult

__all__ = ["CurrentEstimator", "DacEstimator", "Cycle", "CycleResult"]
