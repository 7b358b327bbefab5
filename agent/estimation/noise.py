"""The drift observation's noise model: what a drift's error is made of, learned with the kernel.

A drift (fix minus dead-reckoned end) is wrong by more than the GPS error at its two ends:
- the flight model's (or the vehicle's) speed error and its compass / heading error move the
  dead-reckoned end in proportion to the distance travelled through the water;
- the model (segments, prior, the current's change within the dive) grows with the dive's duration
  and with the drift itself;
- while the vehicle sits at the surface -- before it dives, and between surfacing and its first
  good fix -- it drifts with the surface current, which is not the depth-averaged current the
  drift is meant to measure (the track shows these stretches: dead reckoning does not move);
- a share of the forecast's own uncertainty (how far the field was from known before the dive).

Each is a per-axis standard deviation, summed in variance, with a learned scale. What a drift's
error grows with are its `FEATURES`, computed once per dive by `dive_features`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.estimation.params import Parameterised, defines_own, parameter

NOISE_PRIOR_LOG_STD = 1.5  # noise scales are known to within a factor of a few (log-normal prior spread)
FEATURES = ("duration_s", "distance_m", "surface_s", "forecast_std_m")
N_FEATURES = len(FEATURES)
# Dead reckoning slower than this is the vehicle not moving through the water: at the surface.
STILL_SPEED_MPS = 0.02


def still_ends(time_s, dr_en_m) -> tuple[int, int]:
    """(h, k): the dead-reckoned track does not move over samples 0..h nor k..end (the vehicle at
    the surface before it dives and while it waits for its fix); h = 0 and k = end when it moves
    at once. A track that never moves is all still (h = end, k = 0)."""
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    dr = np.asarray(dr_en_m, dtype=np.float64).reshape(-1, 2)
    still = np.hypot(*np.diff(dr, axis=0).T) <= STILL_SPEED_MPS * np.diff(t)
    if still.all():
        return len(t) - 1, 0
    return int(np.argmin(still)), len(t) - 1 - int(np.argmin(still[::-1]))


def dive_features(time_s, dr_en_m, distance_m: float, forecast_std_m: float = 0.0) -> np.ndarray:
    """(N_FEATURES,) what a dive's drift error grows with (`FEATURES`): its duration, the distance
    travelled through the water, the time at the surface (the still ends of the track) and the
    forecast's std."""
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    h, k = still_ends(t, dr_en_m)
    surface = t[-1] - t[0] if h >= k else (t[h] - t[0]) + (t[-1] - t[k])
    return np.array([t[-1] - t[0], distance_m, surface, forecast_std_m])


@dataclass(frozen=True)
class DriftNoise(Parameterised):
    """Per-axis variance of a drift observation (see the module docstring).

    `rate_mps * duration`, `rel * |drift|`, `distance_rel * distance`, `surface_mps * surface
    time` and `unknown * forecast std`, added in variance to the GPS variance of both fixes.
    """

    rate_mps: float = parameter(1e-3, 1e-5, 0.1, NOISE_PRIOR_LOG_STD)
    rel: float = parameter(0.03, 1e-4, 0.5, NOISE_PRIOR_LOG_STD)
    unknown: float = parameter(0.01, 1e-5, 1.0, NOISE_PRIOR_LOG_STD)
    distance_rel: float = parameter(0.01, 1e-5, 0.2, NOISE_PRIOR_LOG_STD)
    surface_mps: float = parameter(0.05, 1e-4, 1.0, NOISE_PRIOR_LOG_STD)

    @property
    def n_features(self) -> int:
        """Width of the feature rows this model reads (`FEATURES`)."""
        return N_FEATURES

    def _terms(self, features, drift_m) -> dict:
        f = np.asarray(features, dtype=np.float64)
        return {"rate_mps": self.rate_mps * f[..., 0], "rel": self.rel * np.asarray(drift_m, dtype=np.float64),
                "distance_rel": self.distance_rel * f[..., 1], "surface_mps": self.surface_mps * f[..., 2],
                "unknown": self.unknown * f[..., 3]}

    def extra_var_m2(self, features, drift_m) -> np.ndarray:
        """Per-axis variance beyond the GPS error, shaped as `features[..., 0]`."""
        return sum(term * term for term in self._terms(features, drift_m).values())

    def var_m2(self, gps_var_m2, features, drift_m):
        """GPS variance of both fixes plus `extra_var_m2`."""
        return gps_var_m2 + self.extra_var_m2(features, drift_m)

    def has_log_grads(self) -> bool:
        """Whether `var_m2_log_grads` knows every learnable parameter (a subclass may change `var_m2`)."""
        return defines_own(self, "var_m2_log_grads")

    def var_m2_log_grads(self, features, drift_m) -> list:
        """d var_m2 / d log p for each learnable parameter p, in the order of `theta`."""
        terms = self._terms(features, drift_m)
        return [2.0 * terms[name] ** 2 for name in self.learnable_names]


@dataclass(frozen=True)
class FleetNoise(Parameterised):
    """One `DriftNoise` per vehicle, for an estimate that holds several vehicles' dives: their
    flight models, compasses and GPS waits differ, so each learns its own scales. A drift's
    feature row is its `FEATURES` followed by the index of its vehicle's part; each part is
    labelled with its vehicle's name (hyperparameters `<vehicle>_rate_mps`, ...)."""

    parts: tuple[DriftNoise, ...] = ()

    @property
    def n_features(self) -> int:
        return N_FEATURES + 1

    def _split(self, features, drift_m):
        f = np.asarray(features, dtype=np.float64)
        base, owner = f[..., :N_FEATURES], f[..., N_FEATURES].astype(int)
        return base, owner, np.broadcast_to(np.asarray(drift_m, dtype=np.float64), owner.shape)

    def extra_var_m2(self, features, drift_m) -> np.ndarray:
        """Per-axis variance beyond the GPS error, each drift by its own vehicle's part."""
        base, owner, drift = self._split(features, drift_m)
        out = np.zeros(owner.shape)
        for k, part in enumerate(self.parts):
            mine = owner == k
            if np.any(mine):
                out[mine] = part.extra_var_m2(base[mine], drift[mine])
        return out[()] if out.ndim == 0 else out

    def var_m2(self, gps_var_m2, features, drift_m):
        return gps_var_m2 + self.extra_var_m2(features, drift_m)

    def has_log_grads(self) -> bool:
        return defines_own(self, "var_m2_log_grads") and all(p.has_log_grads() for p in self.parts)

    def var_m2_log_grads(self, features, drift_m) -> list:
        """Each part's derivatives in turn (its `theta` order), zero for other vehicles' drifts."""
        base, owner, drift = self._split(features, drift_m)
        return [np.where(owner == k, g, 0.0) for k, part in enumerate(self.parts)
                for g in part.var_m2_log_grads(base, drift)]
