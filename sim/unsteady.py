"""Time-varying currents: every one the curl of a streamfunction at each instant (divergence-free).

Same interface as `sim.flows` (`velocity(points_en_m, time_s)`, `velocity_at(e, n, time_s)`,
`streamfunction(points_en_m, time_s)`, `steady = False`); time is simulated seconds since the
start of the run.

- `UnsteadyDoubleGyre`: the time-dependent double gyre of Shadden, Lekien & Marsden (2005),
  ψ = A sin(π f(x, t)) sin(π y), f = ε sin(ωt) x² + (1 − 2ε sin(ωt)) x on x = u/L ∈ [0, 2],
  y = v/L ∈ [0, 1]: the dividing line between the two gyres sways by ±ε L with period 2π/ω.
- `TidalEllipse`: a uniform tidal current, a sum of harmonic constituents tracing an ellipse.
- `InertialOscillation`: a uniform current turning at the local inertial frequency
  f = 2Ω sin(lat) (clockwise in the northern hemisphere), period 2π/|f| ≈ 12 h / sin|lat|.
- `DriftingEddy`: a Gaussian eddy whose centre moves at a constant velocity.
- `WithTide`: any flow plus a `TidalEllipse` (`with_tide`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.flows import GaussianEddy, _pair, _points

EARTH_ROTATION_RADPS = 7.2921e-5
HOUR_S = 3600.0
DAY_S = 86400.0
# Periods of the main tidal constituents (hours) and their equilibrium-tide amplitudes
# relative to M2 (Schureman's coefficients: M2 0.9081, S2 0.4229, N2 0.1739, K2 0.1150,
# K1 0.5305, O1 0.3769, P1 0.1761, Q1 0.0722).
TIDAL_PERIODS_S = {"M2": 12.4206012 * HOUR_S, "S2": 12.0 * HOUR_S, "N2": 12.65834751 * HOUR_S,
                   "K2": 11.96723606 * HOUR_S, "K1": 23.93447213 * HOUR_S,
                   "O1": 25.81933871 * HOUR_S, "P1": 24.06588766 * HOUR_S,
                   "Q1": 26.868350 * HOUR_S}
TIDAL_RELATIVE_AMPLITUDE = {"M2": 1.0, "S2": 0.4229 / 0.9081, "N2": 0.1739 / 0.9081,
                            "K2": 0.1150 / 0.9081, "K1": 0.5305 / 0.9081, "O1": 0.3769 / 0.9081,
                            "P1": 0.1761 / 0.9081, "Q1": 0.0722 / 0.9081}


def _finite(value, name: str, positive: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{name} must be {'positive and ' if positive else ''}finite, got {value!r}")
    return v


@dataclass(frozen=True)
class UnsteadyDoubleGyre:
    """Shadden et al.'s double gyre (module docstring) in metres: cells of `length_m`, the pair
    spanning 2L along and L across a frame rotated by `rotation_rad` about `offset_en_m` (as
    `sim.flows.DoubleGyre`); the sway is ε sin(ωt + `phase_rad`); `peak_speed_mps` is the
    steady (ε = 0) peak (negative: the circulation reversed)."""

    steady = False
    peak_speed_mps: float = 0.3
    length_m: float = 100e3
    epsilon: float = 0.25
    period_s: float = 2.0 * DAY_S
    offset_en_m: tuple[float, float] = (0.0, 0.0)
    rotation_rad: float = 0.0
    phase_rad: float = 0.0
    _cos: float = field(init=False, repr=False, compare=False)
    _sin: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _finite(self.peak_speed_mps, "peak_speed_mps")
        _finite(self.length_m, "length_m", positive=True)
        _finite(self.period_s, "period_s", positive=True)
        _finite(self.phase_rad, "phase_rad")
        if not (math.isfinite(self.epsilon) and 0.0 <= self.epsilon < 0.5):
            raise ValueError(f"epsilon must be in [0, 0.5), got {self.epsilon!r}")
        object.__setattr__(self, "offset_en_m", _pair(self.offset_en_m, "offset_en_m"))
        object.__setattr__(self, "_cos", math.cos(_finite(self.rotation_rad, "rotation_rad")))
        object.__setattr__(self, "_sin", math.sin(self.rotation_rad))

    @property
    def amplitude_m2ps(self) -> float:
        return self.peak_speed_mps * self.length_m / math.pi

    def _parts(self, e, n, time_s):
        """(f, df/dx, y) at the points: x, y the gyre frame's coordinates over L."""
        c, s = self._cos, self._sin
        de, dn = e - self.offset_en_m[0], n - self.offset_en_m[1]
        x = (c * de + s * dn) / self.length_m
        y = (-s * de + c * dn) / self.length_m
        a = self.epsilon * math.sin(2.0 * math.pi * time_s / self.period_s + self.phase_rad)
        f = a * x * x + (1.0 - 2.0 * a) * x
        dfdx = 2.0 * a * x + 1.0 - 2.0 * a
        return f, dfdx, y

    def _en(self, f, dfdx, y, fn=np):
        """East and north current from the gyre frame's (∂ψ/∂y, −∂ψ/∂x), turned back (`fn`:
        numpy for arrays, math for one point: the vehicle asks at every step)."""
        u = self.peak_speed_mps
        wu = u * fn.sin(math.pi * f) * fn.cos(math.pi * y)
        wv = -u * fn.cos(math.pi * f) * fn.sin(math.pi * y) * dfdx
        return self._cos * wu - self._sin * wv, self._sin * wu + self._cos * wv

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        return np.column_stack(self._en(*self._parts(p[:, 0], p[:, 1], time_s)))

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        return self._en(*self._parts(east_m, north_m, time_s), fn=math)

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        f, _, y = self._parts(p[:, 0], p[:, 1], time_s)
        return self.amplitude_m2ps * np.sin(np.pi * f) * np.sin(np.pi * y)


def _uniform_psi(p: np.ndarray, we: float, wn: float) -> np.ndarray:
    return we * p[:, 1] - wn * p[:, 0]


class _Uniform:
    """Shared methods of spatially uniform, time-varying currents (`current(time_s)`)."""

    steady = False

    def current(self, time_s: float) -> tuple[float, float]:  # pragma: no cover - abstract
        raise NotImplementedError

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        out = np.empty_like(p)
        out[:, 0], out[:, 1] = self.current(time_s)
        return out

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        return self.current(time_s)

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        return _uniform_psi(_points(points_en_m), *self.current(time_s))


@dataclass(frozen=True)
class TidalEllipse(_Uniform):
    """Σ_c a_c [cos(ω_c t − g) M + r sin(ω_c t − g) m]: M the major-axis unit vector
    (`direction_deg` clockwise from north), m = M turned 90° anticlockwise, r = `minor_ratio`,
    g = `phase_deg` (the phase lag: the current lies along M at ω_c t = g); a_c = `major_mps` ×
    the constituent's equilibrium amplitude relative to M2 (TIDAL_RELATIVE_AMPLITUDE)."""

    major_mps: float = 0.2
    constituents: tuple = ("M2",)
    minor_ratio: float = 0.5
    direction_deg: float = 0.0
    phase_deg: float = 0.0
    _terms: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _finite(self.major_mps, "major_mps")
        names = tuple(str(c).upper() for c in self.constituents)
        unknown = [c for c in names if c not in TIDAL_PERIODS_S]
        if unknown or not names:
            raise ValueError(f"constituents must be names from {sorted(TIDAL_PERIODS_S)}, got {list(self.constituents)!r}")
        object.__setattr__(self, "constituents", names)
        d = math.radians(_finite(self.direction_deg, "direction_deg"))
        major = (math.sin(d), math.cos(d))
        minor = (-major[1], major[0])
        r = _finite(self.minor_ratio, "minor_ratio")
        terms = tuple((2.0 * math.pi / TIDAL_PERIODS_S[c], self.major_mps * TIDAL_RELATIVE_AMPLITUDE[c])
                      for c in names)
        lag = math.radians(_finite(self.phase_deg, "phase_deg"))
        object.__setattr__(self, "_terms", (terms, major, (r * minor[0], r * minor[1]), lag))

    def current(self, time_s: float) -> tuple[float, float]:
        terms, major, minor, lag = self._terms
        we = wn = 0.0
        for omega, a in terms:
            c, s = a * math.cos(omega * time_s - lag), a * math.sin(omega * time_s - lag)
            we += c * major[0] + s * minor[0]
            wn += c * major[1] + s * minor[1]
        return we, wn


@dataclass(frozen=True)
class InertialOscillation(_Uniform):
    """w(t) = U (cos(φ0 − f t), sin(φ0 − f t)), f = 2Ω sin(latitude): clockwise in the north,
    anticlockwise in the south; `direction_deg` is φ0 as a bearing (clockwise from north)."""

    speed_mps: float = 0.1
    latitude_deg: float = -33.8
    direction_deg: float = 90.0

    def __post_init__(self) -> None:
        _finite(self.speed_mps, "speed_mps")
        if not (math.isfinite(self.latitude_deg) and 0.0 < abs(self.latitude_deg) <= 90.0):
            raise ValueError(f"latitude_deg must be in [-90, 90] and not 0 (no inertial "
                             f"oscillation at the equator), got {self.latitude_deg!r}")
        _finite(self.direction_deg, "direction_deg")

    @property
    def coriolis_radps(self) -> float:
        return 2.0 * EARTH_ROTATION_RADPS * math.sin(math.radians(self.latitude_deg))

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / abs(self.coriolis_radps)

    def current(self, time_s: float) -> tuple[float, float]:
        phi = math.radians(90.0 - self.direction_deg) - self.coriolis_radps * time_s
        return self.speed_mps * math.cos(phi), self.speed_mps * math.sin(phi)


@dataclass(frozen=True)
class DriftingEddy:
    """A `GaussianEddy` whose centre is `center_en_m` + `drift_en_mps` × t (eddies drift west
    at a few cm/s: the default)."""

    steady = False
    center_en_m: tuple[float, float] = (5e3, 5e3)
    radius_m: float = 20e3
    peak_speed_mps: float = 0.3
    drift_en_mps: tuple[float, float] = (-0.05, 0.0)
    _eddy: GaussianEddy = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "drift_en_mps", _pair(self.drift_en_mps, "drift_en_mps"))
        object.__setattr__(self, "center_en_m", _pair(self.center_en_m, "center_en_m"))
        object.__setattr__(self, "_eddy", GaussianEddy(self.center_en_m, self.radius_m,
                                                       self.peak_speed_mps))

    def at(self, time_s: float) -> GaussianEddy:
        """The eddy frozen at `time_s`."""
        c, v = self.center_en_m, self.drift_en_mps
        return GaussianEddy((c[0] + v[0] * time_s, c[1] + v[1] * time_s), self.radius_m,
                            self.peak_speed_mps)

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        return self.at(time_s).velocity(points_en_m)

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        v = self.drift_en_mps
        return self._eddy.velocity_at(east_m - v[0] * time_s, north_m - v[1] * time_s)

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        return self.at(time_s).streamfunction(points_en_m)


@dataclass(frozen=True)
class WithTide:
    """`base` plus a uniform current that changes in time (`tide`: a `TidalEllipse`, or an
    `InertialOscillation`)."""

    base: object
    tide: TidalEllipse
    steady = False

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        out = self.base.velocity(points_en_m, time_s)
        we, wn = self.tide.current(time_s)
        out[:, 0] += we
        out[:, 1] += wn
        return out

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        be, bn = self.base.velocity_at(east_m, north_m, time_s)
        we, wn = self.tide.current(time_s)
        return be + we, bn + wn

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        return self.base.streamfunction(points_en_m, time_s) + self.tide.streamfunction(points_en_m, time_s)


def with_tide(base, major_mps: float, constituents=("M2",), minor_ratio: float = 0.5,
              direction_deg: float = 0.0):
    """`base` plus a tidal ellipse; `base` itself when `major_mps` is 0."""
    if major_mps == 0:
        return base
    return WithTide(base, TidalEllipse(major_mps, tuple(constituents), minor_ratio, direction_deg))


UNSTEADY_FLOWS = {
    "unsteady-double-gyre": UnsteadyDoubleGyre,
    "inertial": InertialOscillation,
    "drifting-eddy": DriftingEddy,
    "tide": TidalEllipse,
}
