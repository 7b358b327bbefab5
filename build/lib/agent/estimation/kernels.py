"""Covariance kernels for a 2-D current field w = (east_mps, north_mps).

A kernel is a small frozen object holding its hyperparameters with one method, `parts(a, b)`,
returning the three distinct entries (ee, en, nn), each (Na, Nb), of the symmetric 2x2 block
covariance between w at points `a` and w at points `b` (ENU metres); `cov(a, b)` assembles
them into (Na, Nb, 2, 2). Kernels compose by addition. For learning, each kernel exposes its
hyperparameters as unconstrained logs (`theta`, `with_theta`, `bounds`).

All kernels build on the squared exponential e(d) = var exp(-|d|^2 / 2 l^2), d = a - b:

- `Incompressible`: w is the rotated gradient of a streamfunction phi ~ GP(0, s^2 exp(...)),
  w = (d phi/d north, -d phi/d east), with var = s^2 / l^2 the variance of one component.
  The block is the positive-definite covariance (method.md corrects the paper's sign).
- `CurlFree`: w = grad chi, the Hessian-form counterpart (no vorticity).
- `Standard`: independent components, var * e * I2 (the usual comparison kernel).
- `Helmholtz`: Incompressible + CurlFree with their own scales (Berlinghieri et al. 2023).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

LENGTH_BOUNDS_M = (1e3, 3e5)
VAR_BOUNDS_MPS2 = (1e-5, 4.0)
# Spread (in log units) of the weak log-normal priors that keep type-II ML sane on a few dives:
# without them the likelihood of 2-3 drifts is maximised by a length scale at its lower bound.
PRIOR_LOG_STD = {"length_m": 0.35, "var_mps2": 2.0}


def _diffs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    return a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1]


class Kernel:
    """Base: hyperparameters as log-space vectors, and composition by addition."""

    _log_fields: tuple[str, ...] = ()
    _log_bounds: tuple[tuple[float, float], ...] = ()

    def parts(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def cov(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        kee, ken, knn = self.parts(a, b)
        out = np.empty(kee.shape + (2, 2))
        out[..., 0, 0], out[..., 1, 1] = kee, knn
        out[..., 0, 1] = out[..., 1, 0] = ken
        return out

    @property
    def theta(self) -> np.ndarray:
        return np.log([getattr(self, f) for f in self._log_fields])

    def with_theta(self, theta: np.ndarray) -> "Kernel":
        return replace(self, **{f: float(np.exp(t)) for f, t in zip(self._log_fields, theta)})

    @property
    def bounds(self) -> list[tuple[float, float]]:
        return [(np.log(lo), np.log(hi)) for lo, hi in self._log_bounds]

    @property
    def prior_log_std(self) -> np.ndarray:
        return np.array([PRIOR_LOG_STD[f] for f in self._log_fields])

    def hyperparameters(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def __add__(self, other: "Kernel") -> "Sum":
        return Sum(self, other)


@dataclass(frozen=True)
class Incompressible(Kernel):
    """Divergence-free kernel from a squared-exponential streamfunction."""

    length_m: float = 35e3
    var_mps2: float = 0.5
    _log_fields = ("length_m", "var_mps2")
    _log_bounds = (LENGTH_BOUNDS_M, VAR_BOUNDS_MPS2)

    def parts(self, a, b):
        de, dn = _diffs(a, b)
        il2 = 1.0 / self.length_m**2
        e = self.var_mps2 * np.exp(-0.5 * (de * de + dn * dn) * il2)
        ei = e * il2
        return e - ei * dn * dn, ei * de * dn, e - ei * de * de

    def stream_cov(self, a, b) -> np.ndarray:
        """(Na, Nb, 2) covariance of the streamfunction phi(a) with w(b), in m^3/s^2."""
        de, dn = _diffs(a, b)
        e = self.var_mps2 * np.exp(-0.5 * (de * de + dn * dn) / self.length_m**2)
        return np.stack([e * dn, -e * de], axis=-1)


@dataclass(frozen=True)
class CurlFree(Kernel):
    """Irrotational kernel from a squared-exponential velocity potential."""

    length_m: float = 35e3
    var_mps2: float = 0.05
    _log_fields = ("length_m", "var_mps2")
    _log_bounds = (LENGTH_BOUNDS_M, VAR_BOUNDS_MPS2)

    def parts(self, a, b):
        de, dn = _diffs(a, b)
        il2 = 1.0 / self.length_m**2
        e = self.var_mps2 * np.exp(-0.5 * (de * de + dn * dn) * il2)
        ei = e * il2
        return e - ei * de * de, -ei * de * dn, e - ei * dn * dn


@dataclass(frozen=True)
class Standard(Kernel):
    """Independent squared-exponential components: var * e * I2."""

    length_m: float = 35e3
    var_mps2: float = 0.5
    _log_fields = ("length_m", "var_mps2")
    _log_bounds = (LENGTH_BOUNDS_M, VAR_BOUNDS_MPS2)

    def parts(self, a, b):
        de, dn = _diffs(a, b)
        e = self.var_mps2 * np.exp(-0.5 * (de * de + dn * dn) / self.length_m**2)
        return e, np.zeros_like(e), e


@dataclass(frozen=True)
class Sum(Kernel):
    """Sum of two kernels; its theta is the concatenation of theirs."""

    left: Kernel
    right: Kernel

    def parts(self, a, b):
        return tuple(x + y for x, y in zip(self.left.parts(a, b), self.right.parts(a, b)))

    @property
    def theta(self):
        return np.concatenate([self.left.theta, self.right.theta])

    def with_theta(self, theta):
        n = len(self.left.theta)
        return Sum(self.left.with_theta(theta[:n]), self.right.with_theta(theta[n:]))

    @property
    def bounds(self):
        return self.left.bounds + self.right.bounds

    @property
    def prior_log_std(self):
        return np.concatenate([self.left.prior_log_std, self.right.prior_log_std])

    def hyperparameters(self):
        left = {f"div_free_{k}": v for k, v in self.left.hyperparameters().items()}
        right = {f"curl_free_{k}": v for k, v in self.right.hyperparameters().items()}
        return left | right


def Helmholtz(length_m: float = 35e3, var_mps2: float = 0.5,
              curl_length_m: float = 35e3, curl_var_mps2: float = 0.05) -> Sum:
    """Divergence-free plus curl-free parts, each with its own length scale and variance."""
    return Incompressible(length_m, var_mps2) + CurlFree(curl_length_m, curl_var_mps2)


def make_kernel(name: str, length_m: float = 35e3, var_mps2: float = 0.5) -> Kernel:
    """Kernel by name: "incompressible" (default), "standard" or "helmholtz"."""
    if name == "incompressible":
        return Incompressible(length_m, var_mps2)
    if name == "standard":
        return Standard(length_m, var_mps2)
    if name == "helmholtz":
        return Helmholtz(length_m, var_mps2, length_m, 0.1 * var_mps2)
    raise ValueError(f"unknown kernel {name!r}: expected 'incompressible', 'standard' or 'helmholtz'")


def as_matrix(block: np.ndarray) -> np.ndarray:
    """(Na, Nb, 2, 2) block covariance as a (2Na, 2Nb) matrix, point-major ([e0, n0, e1, n1, ...])."""
    na, nb = block.shape[:2]
    return block.transpose(0, 2, 1, 3).reshape(2 * na, 2 * nb)
