"""Next-dive drift forecast skill: driftnav against persistence and the vehicle's own estimate.

For each dive k the measured drift `d_k` (surfacing fix minus the dead-reckoned end) is
compared with three forecasts made before that fix:
- driftnav: the estimator's predicted drift for the dive, from the dives before it;
- persistence: the previous dive's depth-averaged current times this dive's duration,
  `(d_{k-1} / T_{k-1}) * T_k` (what a pilot assumes with no model);
- onboard: the vehicle's own current estimate in force before the fix times `T_k`
  (Seaglider: the basestation's previous-dive DAC; Slocum: `m_water_vx/vy`), where logged.
Errors are Euclidean norms in metres; the RMS of each is taken over the dives every
available forecast covers (the first dive has no persistence and is left out), so the
figures compare like with like. Pure: numbers in, numbers out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

# A forecast's 95 % region: within RADIUS_95 per-axis stds of its mean, sqrt(-2 ln 0.05) (a circular
# 2-D Gaussian holds 95 % of its mass within 2.45 sigma).
RADIUS_95 = 2.45


@dataclass(frozen=True)
class DiveForecast:
    """What was known about one dive: its measured drift and each forecast of it (None if absent)."""

    dive: int | str
    duration_s: float
    measured_drift_en_m: np.ndarray
    driftnav_en_m: np.ndarray | None
    previous_dac_en_mps: np.ndarray | None
    onboard_current_en_mps: np.ndarray | None = None

    @property
    def persistence_en_m(self) -> np.ndarray | None:
        return None if self.previous_dac_en_mps is None else np.asarray(self.previous_dac_en_mps, float) * self.duration_s

    @property
    def onboard_en_m(self) -> np.ndarray | None:
        return None if self.onboard_current_en_mps is None else np.asarray(self.onboard_current_en_mps, float) * self.duration_s


def dive_forecasts(dives: Sequence[int | str], durations_s, measured_drift_en_m, driftnav_en_m,
                   onboard_current_en_mps=None) -> list[DiveForecast]:
    """DiveForecasts for consecutive dives, named by `dives` (the vehicle's own dive numbers where
    known); persistence uses the previous dive's measured drift / duration.

    `driftnav_en_m[k]` and `onboard_current_en_mps[k]` may be None where there is no forecast.
    """
    n = len(dives)
    drifts = np.asarray(measured_drift_en_m, dtype=np.float64).reshape(n, 2)
    T = np.asarray(durations_s, dtype=np.float64).reshape(n)
    if np.any(T <= 0):
        raise ValueError(f"dive_forecasts: durations_s must be positive, got {T[T <= 0].tolist()}")
    onboard = list(onboard_current_en_mps) if onboard_current_en_mps is not None else [None] * n
    if len(driftnav_en_m) != n or len(onboard) != n:
        raise ValueError(f"dive_forecasts: {n} dives but {len(driftnav_en_m)} driftnav and {len(onboard)} onboard forecasts")
    out = []
    for k in range(n):
        prev = drifts[k - 1] / T[k - 1] if k > 0 else None
        name = dives[k] if isinstance(dives[k], str) else int(dives[k])
        out.append(DiveForecast(dive=name, duration_s=float(T[k]), measured_drift_en_m=drifts[k],
                                driftnav_en_m=None if driftnav_en_m[k] is None else np.asarray(driftnav_en_m[k], float),
                                previous_dac_en_mps=prev,
                                onboard_current_en_mps=None if onboard[k] is None else np.asarray(onboard[k], float)))
    return out


def _rms(x: list[float]) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x else None


@dataclass(frozen=True)
class SkillReport:
    """Per-dive forecast errors (m) and their RMS over the scored dives."""

    dives: tuple[int | str, ...]
    driftnav_error_m: tuple[float, ...]
    persistence_error_m: tuple[float, ...]
    onboard_error_m: tuple[float | None, ...]

    @property
    def n_dives(self) -> int:
        return len(self.dives)

    @property
    def driftnav_rms_m(self) -> float | None:
        return _rms(list(self.driftnav_error_m))

    @property
    def persistence_rms_m(self) -> float | None:
        return _rms(list(self.persistence_error_m))

    @property
    def onboard_rms_m(self) -> float | None:
        values = [e for e in self.onboard_error_m if e is not None]
        return _rms(values) if len(values) == len(self.onboard_error_m) else None

    def line(self) -> str:
        def fmt(v):
            return "n/a" if v is None else f"{v:.0f} m"
        return (f"next-dive drift forecast RMS: driftnav {fmt(self.driftnav_rms_m)}, "
                f"persistence {fmt(self.persistence_rms_m)}, onboard {fmt(self.onboard_rms_m)} ({self.n_dives} dives)")

    def to_dict(self) -> dict:
        """JSON-able form for the summary's `forecast` key."""
        return {"n_dives": self.n_dives,
                "rms_m": {"driftnav": self.driftnav_rms_m, "persistence": self.persistence_rms_m,
                          "onboard": self.onboard_rms_m},
                "dives": [{"dive": d, "driftnav_error_m": a, "persistence_error_m": b, "onboard_error_m": c}
                          for d, a, b, c in zip(self.dives, self.driftnav_error_m, self.persistence_error_m,
                                                self.onboard_error_m)],
                "line": self.line()}


def forecast_skill(forecasts: Sequence[DiveForecast]) -> SkillReport:
    """Score the dives that have both a driftnav and a persistence forecast.

    Onboard RMS is reported only when every scored dive has an onboard forecast (else n/a,
    with the per-dive errors still listed), so the three numbers are over the same dives.
    """
    dives, dn, pe, ob = [], [], [], []
    for f in forecasts:
        if f.driftnav_en_m is None or f.persistence_en_m is None:
            continue
        measured = np.asarray(f.measured_drift_en_m, dtype=np.float64)
        dives.append(f.dive)
        dn.append(float(np.linalg.norm(f.driftnav_en_m - measured)))
        pe.append(float(np.linalg.norm(f.persistence_en_m - measured)))
        ob.append(None if f.onboard_en_m is None else float(np.linalg.norm(f.onboard_en_m - measured)))
    return SkillReport(dives=tuple(dives), driftnav_error_m=tuple(dn), persistence_error_m=tuple(pe),
                       onboard_error_m=tuple(ob))
