"""driftnav: ocean-current estimation from surfacing drifts (GP-EM) and current-compensated steering.

Importing the package loads nothing else: `from agent import CurrentEstimator` imports the
estimator (numpy, scipy) on first use, so `import agent.core...` or the simulator stay light.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from agent.core.records import Cycle, CycleResult
    from agent.estimation.estimator import CurrentEstimator, DacEstimator

_HOMES = {"CurrentEstimator": "agent.estimation.estimator", "DacEstimator": "agent.estimation.estimator",
          "Cycle": "agent.core.records", "CycleResult": "agent.core.records"}
__all__ = ["CurrentEstimator", "DacEstimator", "Cycle", "CycleResult"]


def __getattr__(name: str):
    """The public names, imported from their modules when first asked for (PEP 562)."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'agent' has no attribute {name!r}")
    return getattr(importlib.import_module(home), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
