"""One field from several vehicles' dives, and what it is worth to each vehicle's next dive.

Pure: cycles in (every vehicle's in one frame and on one clock, each named by its vehicle:
`agent.core.fleet`), an estimate and scores out. The fused estimate is the configured estimator
(by default the ensemble, every member fusing all vehicles) fed every vehicle's dives in the
order they surfaced, each vehicle with its own speed scale, heading bias and noise
(`agent.estimation.vehicles`). Each dive's forecast is the one the estimator made before that
dive's fix, from the dives that had surfaced before it, whichever vehicle flew them.

Per vehicle three forecasts of each of its dives after its first are scored (the skill report's
measure, `agent.recording.skill`): the fused one, the same estimator fed that vehicle's dives
alone, and persistence (its previous dive's depth-averaged current times this dive's duration).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agent.core.estimator_config import EstimatorConfig
from agent.core.records import Cycle
from agent.estimation.ensemble import make_estimator


def _rms(errors) -> float | None:
    return float(np.sqrt(np.mean(np.square(errors)))) if len(errors) else None


def _ratio(a, b) -> float | None:
    return None if a is None or not b else a / b


@dataclass(frozen=True)
class VehicleSkill:
    """One vehicle's scored dives (its index of each) and the three forecasts' errors (m)."""

    vehicle: str
    n_dives: int
    dives: tuple[int, ...]
    fused_error_m: tuple[float, ...]
    alone_error_m: tuple[float, ...]
    persistence_error_m: tuple[float, ...]

    @property
    def rms_m(self) -> dict[str, float | None]:
        return {"fused": _rms(self.fused_error_m), "alone": _rms(self.alone_error_m),
                "persistence": _rms(self.persistence_error_m)}

    def to_dict(self) -> dict:
        rms = self.rms_m
        return {"dives": self.n_dives, "scored_dives": len(self.dives), "rms_m": rms,
                "fused_over_alone": _ratio(rms["fused"], rms["alone"]),
                "fused_over_persistence": _ratio(rms["fused"], rms["persistence"]),
                "alone_over_persistence": _ratio(rms["alone"], rms["persistence"]),
                "per_dive": [{"dive": d, "fused_error_m": a, "alone_error_m": b, "persistence_error_m": c}
                             for d, a, b, c in zip(self.dives, self.fused_error_m, self.alone_error_m,
                                                   self.persistence_error_m)]}


@dataclass
class Fusion:
    """The fused estimate, every dive in the order it was fed, and each vehicle's scores."""

    estimator: object
    cycles: list[Cycle]
    skills: dict[str, VehicleSkill] = field(default_factory=dict)

    @property
    def pooled_rms_m(self) -> dict[str, float | None]:
        """The three forecasts' RMS over every vehicle's scored dives together."""
        return {k: _rms([e for s in self.skills.values() for e in getattr(s, f"{k}_error_m")])
                for k in ("fused", "alone", "persistence")}

    def to_dict(self) -> dict:
        est = self.estimator
        pooled = self.pooled_rms_m
        return {"vehicles": {v: s.to_dict() | {"errors": est.vehicle_errors(v)} for v, s in self.skills.items()},
                "pooled_rms_m": pooled, "pooled_fused_over_alone": _ratio(pooled["fused"], pooled["alone"]),
                "pooled_fused_over_persistence": _ratio(pooled["fused"], pooled["persistence"]),
                "dives": len(self.cycles), "hyperparameters": dict(est.hyperparameters_)}


def forecasts(estimator, cycles: list[Cycle]) -> list[np.ndarray | None]:
    """Feed `cycles` in order; each one's drift forecast made before its fix (None for the first)."""
    out = []
    for k, cycle in enumerate(cycles):
        result = estimator.add_cycle(cycle)
        out.append(None if k == 0 else np.asarray(result.predicted_drift_en_m, float))
    return out


def by_surfacing(dives: dict[str, list[Cycle]]) -> list[Cycle]:
    """Every vehicle's cycles (named by it) in the order they surfaced (ties: the vehicles' order)."""
    named = [(c.surface_time_s, k, j, c if c.vehicle == v else _named(c, v))
             for k, (v, cycles) in enumerate(dives.items()) for j, c in enumerate(cycles)]
    return [c for *_, c in sorted(named, key=lambda x: x[:3])]


def _named(cycle: Cycle, vehicle: str) -> Cycle:
    return Cycle(cycle.time_s, cycle.dr_en_m, cycle.fix_en_m, cycle.start_std_m, cycle.fix_std_m, vehicle=vehicle)


def fuse(dives: dict[str, list[Cycle]], config: EstimatorConfig | None = None,
         alone: dict[str, list] | None = None) -> Fusion:
    """The fused estimate of `dives` ({vehicle: its cycles in surfacing order, in one frame and on
    one clock}) and each vehicle's scores. `alone`: {vehicle: each of its dives' forecast from its
    own dives only} when already known (a replay made them, with the same configuration);
    otherwise each vehicle's dives are run alone here."""
    if not dives or not all(dives.values()):
        raise ValueError("fusion needs at least one vehicle, each with at least one dive")
    config = config or EstimatorConfig()
    cycles = by_surfacing(dives)
    fused = make_estimator(config)
    predicted = forecasts(fused, cycles)
    mine: dict[str, list] = {v: [] for v in dives}
    for c, p in zip(cycles, predicted):
        mine[c.vehicle].append(p)
    out = Fusion(fused, cycles)
    for vehicle, own in dives.items():
        alone_own = alone[vehicle] if alone is not None else \
            forecasts(make_estimator(config), [_named(c, vehicle) for c in own])
        if len(alone_own) != len(own):
            raise ValueError(f"vehicle {vehicle!r}: {len(own)} dives but {len(alone_own)} forecasts of them alone")
        out.skills[vehicle] = score(vehicle, own, mine[vehicle], alone_own)
    return out


def score(vehicle: str, cycles: list[Cycle], fused, alone) -> VehicleSkill:
    """A vehicle's dives after its first, each forecast three ways (module docstring)."""
    kept, errors = [], ([], [], [])
    for k in range(1, len(cycles)):
        if fused[k] is None or alone[k] is None:
            continue
        measured = cycles[k].drift_en_m
        persistence = cycles[k - 1].drift_en_m / cycles[k - 1].duration_s * cycles[k].duration_s
        kept.append(k)
        for e, forecast in zip(errors, (fused[k], alone[k], persistence)):
            e.append(float(np.linalg.norm(np.asarray(forecast, float) - measured)))
    return VehicleSkill(vehicle, len(cycles), tuple(kept), *(tuple(e) for e in errors))
