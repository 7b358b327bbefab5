"""Stationary covariances in time, k_t(dt) with dt = t_a - t_b, that multiply a spatial kernel.

`TimeSE`, `TimeMatern52`, `TimeMatern12` (a learned coherence time tau; tau = inf is the static
kernel exactly) and `Oscillation` (cos(omega dt) exp(-dt^2 / 2 tau^2): a tidal constituent or the
inertial oscillation). Each is a scalar covariance in time, so `kernels.SpaceTime(space, factor)`
is still the covariance of the curl of a streamfunction: divergence-free at every instant.

Each factor is exactly 0 beyond a finite `horizon_s` (where it falls under NEGLIGIBLE_FACTOR):
observations further apart in time than every term's horizon are uncorrelated, which the GP uses
to skip them.

Each factor owns its derivative: `log_grads(dt)` gives dk_t / d log p for each learnable
parameter p, in the order of its theta. With x = dt / tau:

    SE and the oscillation's envelope: k_t x^2,    Matern-5/2 (s = sqrt5 |dt| / tau): s^2 (1 + s) e^-s / 3,
    Matern-1/2: k_t |x|.

A subclass may change `factor`: it has an exact derivative only if it defines `log_grads` itself
(`has_gradient`); otherwise learning falls back on numerical differences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.estimation.params import Parameterised, defines_own, parameter

TAU_BOUNDS_S = (600.0, 1e8)
TAU_PRIOR_LOG_STD = 1.5   # coherence time: hours to weeks within two spreads of 2 days

# Time factors below this are set to exactly 0 (a covariance under float64 rounding of the
# variances it is added to): each time factor then has a finite horizon, beyond which
# observations cannot change the estimate, and updates skip them (cost bounded in mission length).
NEGLIGIBLE_FACTOR = 1e-16
SE_CUTOFF = math.sqrt(-2.0 * math.log(NEGLIGIBLE_FACTOR))   # |dt| / tau where exp(-r^2 / 2) = that


def _matern52_cutoff() -> float:
    """r = sqrt5 |dt| / tau where (1 + r + r^2 / 3) exp(-r) falls to NEGLIGIBLE_FACTOR (bisection)."""
    lo, hi = 1.0, 100.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if (1.0 + mid + mid * mid / 3.0) * math.exp(-mid) > NEGLIGIBLE_FACTOR else (lo, mid)
    return hi


MATERN52_CUTOFF = _matern52_cutoff()
MATERN12_CUTOFF = -math.log(NEGLIGIBLE_FACTOR)   # |dt| / tau where exp(-r) falls to NEGLIGIBLE_FACTOR

OMEGA_EARTH_RADPS = 7.2921e-5  # sidereal rotation rate of the Earth
HOUR_S = 3600.0
# Periods of the main tidal constituents (Doodson / IHO tables, rounded to 0.01 h).
TIDAL_PERIODS_S = {"M2": 12.42 * HOUR_S, "S2": 12.00 * HOUR_S, "K1": 23.93 * HOUR_S, "O1": 25.82 * HOUR_S}


def _tau(default):
    return parameter(default, *TAU_BOUNDS_S, TAU_PRIOR_LOG_STD)


def inertial_period_s(latitude_deg: float) -> float:
    """2 pi / f, f = 2 Omega sin|lat|: the period of inertial oscillations (inf at the equator)."""
    s = abs(math.sin(math.radians(latitude_deg)))
    return math.inf if s < 1e-9 else 2.0 * math.pi / (2.0 * OMEGA_EARTH_RADPS * s)


def gaussian_envelope(dt: np.ndarray, tau_s: float) -> np.ndarray:
    """exp(-dt^2 / 2 tau^2), exactly 0 beyond SE_CUTOFF tau (one new array)."""
    r = dt * (1.0 / tau_s)
    r *= r
    far = r > SE_CUTOFF * SE_CUTOFF
    r *= -0.5
    np.exp(r, out=r)
    r[far] = 0.0
    return r


@dataclass(frozen=True)
class TimeFactor(Parameterised):
    """A stationary scalar covariance in time with a learnable coherence time `tau_s`."""

    @property
    def horizon_s(self) -> float:
        """|dt| beyond which the factor is exactly 0."""
        raise NotImplementedError

    def factor(self, dt: np.ndarray) -> np.ndarray:
        """k_t(dt), (Na, Nb) from the (Na, Nb) time offsets."""
        raise NotImplementedError

    def log_grads(self, dt: np.ndarray) -> list[np.ndarray]:
        """dk_t / d log p for each learnable parameter p, in the order of theta."""
        out = []
        for name in self.learnable_names:
            if name != "tau_s":
                raise ValueError(f"no derivative rule for parameter {name!r} of {type(self).__name__}")
            out.append(self.tau_log_grad(dt))
        return out

    def tau_log_grad(self, dt: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @property
    def has_gradient(self) -> bool:
        """Whether this class gives its own derivative rule (a subclass inherits none)."""
        return defines_own(self, "tau_log_grad")


def _se_tau_log_grad(time, dt: np.ndarray) -> np.ndarray:
    """d exp(-dt^2 / 2 tau^2) / d log tau, times whatever else the factor holds: k_t x^2."""
    x2 = dt * (1.0 / time.tau_s)
    x2 *= x2
    return time.factor(dt) * x2


@dataclass(frozen=True)
class TimeSE(TimeFactor):
    """exp(-dt^2 / 2 tau^2): smooth evolution over the coherence time tau (inf: static)."""

    tau_s: float = _tau(2 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return SE_CUTOFF * self.tau_s

    def factor(self, dt: np.ndarray) -> np.ndarray:
        return gaussian_envelope(dt, self.tau_s)

    tau_log_grad = _se_tau_log_grad


@dataclass(frozen=True)
class TimeMatern52(TimeFactor):
    """Matern-5/2 in time: (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r), r = |dt| / tau; rougher than SE."""

    tau_s: float = _tau(2 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return MATERN52_CUTOFF * self.tau_s / math.sqrt(5.0)

    def factor(self, dt: np.ndarray) -> np.ndarray:
        r = math.sqrt(5.0) * np.abs(dt) / self.tau_s
        out = (1.0 + r + r * r / 3.0) * np.exp(-r)
        out[r > MATERN52_CUTOFF] = 0.0
        return out

    def tau_log_grad(self, dt: np.ndarray) -> np.ndarray:
        s = (math.sqrt(5.0) / self.tau_s) * np.abs(dt)
        return s * s * (1.0 + s) * np.exp(-s) / 3.0


@dataclass(frozen=True)
class TimeMatern12(TimeFactor):
    """Matern-1/2 (Ornstein-Uhlenbeck) in time: exp(-|dt| / tau). A Markov process: the current
    of each dive is the last one's plus a random change, so with a long spatial scale the
    forecast is an exponentially weighted mean of past dive currents (persistence's smooth kin)."""

    tau_s: float = _tau(2 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return MATERN12_CUTOFF * self.tau_s

    def factor(self, dt: np.ndarray) -> np.ndarray:
        r = np.abs(dt) * (1.0 / self.tau_s)
        far = r > MATERN12_CUTOFF
        np.negative(r, out=r)
        np.exp(r, out=r)
        r[far] = 0.0
        return r

    def tau_log_grad(self, dt: np.ndarray) -> np.ndarray:
        return self.factor(dt) * (np.abs(dt) / self.tau_s)


@dataclass(frozen=True)
class Oscillation(TimeFactor):
    """cos(2 pi dt / period) exp(-dt^2 / 2 tau^2): a quasi-periodic term (tide, inertial)."""

    period_s: float = TIDAL_PERIODS_S["M2"]
    tau_s: float = _tau(10 * 86400.0)

    @property
    def horizon_s(self) -> float:
        return SE_CUTOFF * self.tau_s

    def factor(self, dt: np.ndarray) -> np.ndarray:
        return np.cos((2.0 * math.pi / self.period_s) * dt) * gaussian_envelope(dt, self.tau_s)

    tau_log_grad = _se_tau_log_grad   # the cosine does not depend on tau: the envelope's rule
