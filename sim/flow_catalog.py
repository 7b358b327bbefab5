"""Every flow the simulator knows, by name: the steady ones (`sim.flows`) and the time-varying
ones (`sim.unsteady`), for its command line and configuration."""

from __future__ import annotations

from sim.flows import STEADY_FLOWS
from sim.unsteady import UNSTEADY_FLOWS

FLOWS = {**STEADY_FLOWS, **UNSTEADY_FLOWS}


def flow_names() -> list[str]:
    """Every name `flow_from_name` knows, steady ones first."""
    return list(FLOWS)


def flow_from_name(name: str, **params):
    """Build a flow for a CLI: a steady one ("uniform", "double-gyre", "eddy", "random", which
    takes `seed`) or a time-varying one ("unsteady-double-gyre", "inertial", "drifting-eddy")."""
    key = str(name).strip().lower().replace("_", "-")
    if key not in FLOWS:
        raise ValueError(f"unknown flow {name!r}; choose one of {sorted(FLOWS)}")
    try:
        return FLOWS[key](**params)
    except TypeError as exc:
        raise TypeError(f"flow {key!r}: bad parameters {sorted(params)}: {exc}") from None
