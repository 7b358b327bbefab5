"""Synthetic ocean currents from streamfunctions, so every field is exactly divergence-free.

Convention: points are local ENU metres, (east, north); the current is
w = (east_mps, north_mps) = (∂ψ/∂north, −∂ψ/∂east) for a streamfunction ψ in m²/s, so every
field is divergence-free at every instant.

Every flow is a small frozen dataclass with
  - `velocity(points_en_m, time_s=0.0) -> (N, 2)` for (2,) or (N, 2) points (analytic, float64),
  - `streamfunction(points_en_m, time_s=0.0) -> (N,)`,
  - `__call__ = velocity`,
  - `velocity_at(east_m, north_m, time_s=0.0) -> (east_mps, north_mps)`: the same field on two
    Python floats, for integrators that step one point at a time (no numpy overhead per call),
  - `steady`: True when time is ignored (uniform, double gyre, eddy); time is simulated
    seconds since the start. Time-varying flows live in `sim.unsteady`; every flow by name in
    `sim.flow_catalog`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _points(points_en_m) -> np.ndarray:
    """(2,) or (N, 2) -> (N, 2) float64; anything else is an error naming the shape."""
    p = np.asarray(points_en_m, dtype=np.float64)
    if p.shape == (2,):
        return p.reshape(1, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points_en_m must have shape (2,) or (N, 2), got {p.shape}")
    return p


def _pair(value, name: str) -> tuple[float, float]:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be two finite numbers (east, north), got {value!r}")
    return float(v[0]), float(v[1])


@dataclass(frozen=True)
class UniformFlow:
    """The same current everywhere: ψ = u_e·n − u_n·e."""

    steady = True

    east_mps: float
    north_mps: float

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        out = np.empty_like(p)
        out[:, 0] = self.east_mps
        out[:, 1] = self.north_mps
        return out

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        return self.east_mps, self.north_mps

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        return self.east_mps * p[:, 1] - self.north_mps * p[:, 0]


@dataclass(frozen=True)
class DoubleGyre:
    """ψ = A sin(πu/L) sin(πv/L), A = U L/π, in a frame rotated by θ and shifted by an offset.

    (u, v) = R(−θ)(x − offset). The peak speed is |U|; a negative U reverses the circulation.
    Each L×L cell holds one gyre, neighbouring cells turn opposite ways.
    """

    steady = True
    peak_speed_mps: float
    length_m: float = 100e3
    rotation_rad: float = 0.0
    offset_en_m: tuple[float, float] = (0.0, 0.0)
    _cos: float = field(init=False, repr=False, compare=False)
    _sin: float = field(init=False, repr=False, compare=False)
    _k: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.length_m) and self.length_m > 0):
            raise ValueError(f"length_m must be positive and finite, got {self.length_m!r}")
        if not np.isfinite(self.peak_speed_mps):
            raise ValueError(f"peak_speed_mps must be finite, got {self.peak_speed_mps!r}")
        object.__setattr__(self, "offset_en_m", _pair(self.offset_en_m, "offset_en_m"))
        object.__setattr__(self, "_cos", math.cos(self.rotation_rad))
        object.__setattr__(self, "_sin", math.sin(self.rotation_rad))
        object.__setattr__(self, "_k", math.pi / self.length_m)

    @property
    def amplitude_m2ps(self) -> float:
        return self.peak_speed_mps * self.length_m / math.pi

    def _local(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        de = p[:, 0] - self.offset_en_m[0]
        dn = p[:, 1] - self.offset_en_m[1]
        return self._cos * de + self._sin * dn, -self._sin * de + self._cos * dn

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        u, v = self._local(p)
        a, b = self._k * u, self._k * v
        sa, ca, sb, cb = np.sin(a), np.cos(a), np.sin(b), np.cos(b)
        wu = self.peak_speed_mps * sa * cb  # ∂ψ/∂v
        wv = -self.peak_speed_mps * ca * sb  # −∂ψ/∂u
        out = np.empty_like(p)
        out[:, 0] = self._cos * wu - self._sin * wv
        out[:, 1] = self._sin * wu + self._cos * wv
        return out

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        de = east_m - self.offset_en_m[0]
        dn = north_m - self.offset_en_m[1]
        c, s, k, U = self._cos, self._sin, self._k, self.peak_speed_mps
        a = k * (c * de + s * dn)
        b = k * (c * dn - s * de)
        wu = U * math.sin(a) * math.cos(b)
        wv = -U * math.cos(a) * math.sin(b)
        return c * wu - s * wv, s * wu + c * wv

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        u, v = self._local(_points(points_en_m))
        return self.amplitude_m2ps * np.sin(self._k * u) * np.sin(self._k * v)


@dataclass(frozen=True)
class GaussianEddy:
    """ψ = A exp(−r²/2R²) about a centre; the speed peaks at r = R with |peak_speed_mps|.

    Positive peak speed turns counter-clockwise (seen from above, east right, north up).
    """

    steady = True
    center_en_m: tuple[float, float]
    radius_m: float
    peak_speed_mps: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m must be positive and finite, got {self.radius_m!r}")
        if not np.isfinite(self.peak_speed_mps):
            raise ValueError(f"peak_speed_mps must be finite, got {self.peak_speed_mps!r}")
        object.__setattr__(self, "center_en_m", _pair(self.center_en_m, "center_en_m"))

    @property
    def amplitude_m2ps(self) -> float:
        # |w| = |A| r/R² exp(−r²/2R²), maximal at r = R: |A| e^{−1/2}/R.
        return self.peak_speed_mps * self.radius_m * math.exp(0.5)

    def velocity(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        de = p[:, 0] - self.center_en_m[0]
        dn = p[:, 1] - self.center_en_m[1]
        r2 = 1.0 / (self.radius_m * self.radius_m)
        g = -self.amplitude_m2ps * r2 * np.exp(-0.5 * (de * de + dn * dn) * r2)  # ∇ψ = g·d
        out = np.empty_like(p)
        out[:, 0] = g * dn
        out[:, 1] = -g * de
        return out

    __call__ = velocity

    def velocity_at(self, east_m: float, north_m: float, time_s: float = 0.0) -> tuple[float, float]:
        de = east_m - self.center_en_m[0]
        dn = north_m - self.center_en_m[1]
        r2 = 1.0 / (self.radius_m * self.radius_m)
        g = -self.amplitude_m2ps * r2 * math.exp(-0.5 * (de * de + dn * dn) * r2)
        return g * dn, -g * de

    def streamfunction(self, points_en_m, time_s: float = 0.0) -> np.ndarray:
        p = _points(points_en_m)
        de = p[:, 0] - self.center_en_m[0]
        dn = p[:, 1] - self.center_en_m[1]
        return self.amplitude_m2ps * np.exp(-0.5 * (de * de + dn * dn) / self.radius_m**2)


def random_double_gyre(rng: np.random.Generator, length_m: float = 100e3) -> DoubleGyre:
    """One Monte Carlo field (method.md): θ ~ U[0, 2π), offset ~ U[−L/2, L/2]², U ~ ±U[0.1, 0.4]."""
    rotation = float(rng.uniform(0.0, 2.0 * math.pi))
    offset = rng.uniform(-0.5 * length_m, 0.5 * length_m, size=2)
    speed = float(rng.uniform(0.1, 0.4)) * (1.0 if rng.random() < 0.5 else -1.0)
    return DoubleGyre(
        peak_speed_mps=speed,
        length_m=length_m,
        rotation_rad=rotation,
        offset_en_m=(float(offset[0]), float(offset[1])),
    )


def _random(seed: int = 0, length_m: float = 100e3) -> DoubleGyre:
    return random_double_gyre(np.random.default_rng(seed), length_m=length_m)


STEADY_FLOWS = {
    "uniform": UniformFlow,
    "double-gyre": DoubleGyre,
    "eddy": GaussianEddy,
    "random": _random,
}
