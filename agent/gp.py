"""Gaussian process over the current field, observed through linear functionals.

Every observation is a weighted sum of the field at a few nodes, `sum_q weight_q w(node_q)`,
plus Gaussian noise: a drift is the time integral of the current along a dive (weights are
segment durations, method.md "way 2"), a direct measurement (ADCP, mooring) or one of the
paper's pseudo-targets is a single node of weight 1. Covariances between observations are
the kernel's blocks summed with those weights, so the GP never needs to know which is which.

Numerics: the Gram matrix is held as a Cholesky factor. Adding an observation appends a block
row to the factor (O(n^2)) instead of refactoring; changing hyperparameters refactors. No
explicit inverse anywhere; `cholesky` adds escalating jitter only when a factorisation fails.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import sparse
from scipy.linalg import solve_triangular

from .kernels import Kernel

DRIFT, DIRECT = 0, 1


def cholesky(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric PSD matrix, adding jitter only when needed."""
    scale = max(float(np.mean(np.diag(a))), 1e-300) if a.size else 1.0
    for jitter in (0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4):
        try:
            return np.linalg.cholesky(a + (jitter * scale) * np.eye(a.shape[0]) if jitter else a)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError(f"matrix of size {a.shape[0]} is not positive definite even with jitter")


@dataclass(frozen=True)
class DriftNoise:
    """Per-axis variance of a drift observation (method.md, "the trap").

    GPS error at both ends of the dive (known from the fixes) plus a dead-reckoning / model term
    that grows with the dive: `rate_mps * duration` and `rel * |drift|`. Both scales are learned.
    """

    rate_mps: float = 1e-3
    rel: float = 0.03
    unknown: float = 0.01
    _log_fields = ("rate_mps", "rel", "unknown")
    _log_bounds = ((1e-5, 0.1), (1e-4, 0.5), (1e-5, 1.0))
    prior_log_std = np.array([1.5, 1.5, 1.5])

    def var_m2(self, gps_var_m2, duration_s, drift_m, forecast_std_m=0.0):
        return (gps_var_m2 + (self.rate_mps * duration_s) ** 2 + (self.rel * drift_m) ** 2
                + (self.unknown * forecast_std_m) ** 2)

    @property
    def theta(self) -> np.ndarray:
        return np.log([getattr(self, f) for f in self._log_fields])

    def with_theta(self, theta) -> "DriftNoise":
        return replace(self, **{f: float(np.exp(t)) for f, t in zip(self._log_fields, theta)})

    @property
    def bounds(self):
        return [(np.log(lo), np.log(hi)) for lo, hi in self._log_bounds]


class FunctionalGP:
    """GP posterior of w given observations that are weighted sums of w at nodes."""

    def __init__(self, kernel: Kernel, noise: DriftNoise = DriftNoise()):
        self.kernel = kernel
        self.noise = noise
        self._nodes = np.empty((0, 2))
        self._weights = np.empty(0)
        self._starts: list[int] = []
        self._values = np.empty((0, 2))
        self._kind = np.empty(0, dtype=int)
        self._fixed_var = np.empty((0, 2))  # GPS variance for drifts, std^2 for direct ones
        self._duration = np.empty(0)
        self._forecast_std = np.empty(0)
        self._w_cache: sparse.csr_matrix | None = None
        self._chol = np.empty((0, 0))
        self._alpha = np.empty(0)

    # ----- data -----
    @property
    def n_obs(self) -> int:
        return len(self._starts)

    @property
    def n_nodes(self) -> int:
        return len(self._weights)

    def _noise_var(self, kind, fixed_var, duration, values, noise: DriftNoise, forecast_std) -> np.ndarray:
        """(n, 2) per-axis noise variance of observations."""
        drift_m = np.hypot(values[:, 0], values[:, 1])
        drift_var = noise.var_m2(fixed_var, duration[:, None], drift_m[:, None], forecast_std[:, None])
        return np.where((kind == DRIFT)[:, None], drift_var, fixed_var)

    @staticmethod
    def _weight_matrix(weights, starts) -> sparse.csr_matrix:
        """(nodes, observations) sparse matrix summing each observation's weighted nodes."""
        owner = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(weights))))
        return sparse.csr_matrix((weights, (np.arange(len(weights)), owner)), shape=(len(weights), len(starts)))

    @property
    def _w(self) -> sparse.csr_matrix:
        if self._w_cache is None:
            self._w_cache = self._weight_matrix(self._weights, self._starts)
        return self._w_cache

    @staticmethod
    def _assemble(kee, ken, knn) -> np.ndarray:
        out = np.empty((2 * kee.shape[0], 2 * kee.shape[1]))
        out[0::2, 0::2], out[0::2, 1::2], out[1::2, 0::2], out[1::2, 1::2] = kee, ken, ken, knn
        return out

    def cross(self, points: np.ndarray, kernel: Kernel | None = None) -> np.ndarray:
        """(2N, 2n) covariance of w at `points` with every observation (before noise)."""
        kernel = kernel or self.kernel
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.n_obs == 0:
            return np.zeros((2 * len(points), 0))
        w = self._w
        return self._assemble(*(np.asarray(part @ w) for part in kernel.parts(points, self._nodes)))

    def _functional_gram(self, nodes_a, w_a, starts_a, nodes_b, w_b, starts_b, kernel) -> np.ndarray:
        wa, wb = self._weight_matrix(w_a, starts_a), self._weight_matrix(w_b, starts_b)
        return self._assemble(*(np.asarray((wa.T @ (part @ wb))) for part in kernel.parts(nodes_a, nodes_b)))

    def gram(self, kernel: Kernel | None = None, noise: DriftNoise | None = None) -> np.ndarray:
        """(2n, 2n) covariance of all observations including their noise."""
        kernel = kernel or self.kernel
        noise = noise or self.noise
        k = self._functional_gram(self._nodes, self._weights, self._starts,
                                  self._nodes, self._weights, self._starts, kernel)
        r = self._noise_var(self._kind, self._fixed_var, self._duration, self._values, noise, self._forecast_std)
        return k + np.diag(r.reshape(-1))

    def add(self, nodes_en_m, weights, value, *, kind: int = DRIFT, fixed_var_m2=(0.0, 0.0),
            duration_s: float = 0.0, forecast_std_m: float = 0.0) -> None:
        """Append one observation and extend the Cholesky factor by its block row."""
        nodes = np.asarray(nodes_en_m, dtype=np.float64).reshape(-1, 2)
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        value = np.asarray(value, dtype=np.float64).reshape(1, 2)
        fixed = np.asarray(fixed_var_m2, dtype=np.float64).reshape(1, 2)
        if len(nodes) != len(weights) or len(nodes) == 0:
            raise ValueError(f"observation needs matching nodes and weights, got {len(nodes)} and {len(weights)}")
        if not (np.all(np.isfinite(nodes)) and np.all(np.isfinite(weights)) and np.all(np.isfinite(value))):
            raise ValueError("observation has non-finite nodes, weights or value")
        start = [0]
        k_new = self._functional_gram(nodes, weights, start, nodes, weights, start, self.kernel)
        r = self._noise_var(np.array([kind]), fixed, np.array([duration_s]), value, self.noise,
                            np.array([forecast_std_m]))
        k_new = k_new + np.diag(r.reshape(-1))
        if self.n_obs:
            k_old = self._functional_gram(self._nodes, self._weights, self._starts,
                                          nodes, weights, start, self.kernel)
            l12 = self._forward(k_old)
            l22 = cholesky(k_new - l12.T @ l12)
            n = self._chol.shape[0]
            chol = np.zeros((n + 2, n + 2))
            chol[:n, :n] = self._chol
            chol[n:, :n] = l12.T
            chol[n:, n:] = l22
        else:
            chol = cholesky(k_new)
        self._starts.append(self.n_nodes)
        self._nodes = np.vstack([self._nodes, nodes])
        self._weights = np.concatenate([self._weights, weights])
        self._values = np.vstack([self._values, value])
        self._kind = np.append(self._kind, kind)
        self._fixed_var = np.vstack([self._fixed_var, fixed])
        self._duration = np.append(self._duration, duration_s)
        self._forecast_std = np.append(self._forecast_std, forecast_std_m)
        self._w_cache = None
        self._chol = chol
        self._alpha = self.solve(self._values.reshape(-1))

    def set_hyperparameters(self, kernel: Kernel, noise: DriftNoise) -> None:
        """Change kernel and noise, refactoring the Gram matrix once."""
        self.kernel, self.noise = kernel, noise
        if self.n_obs:
            self._chol = cholesky(self.gram())
            self._alpha = self.solve(self._values.reshape(-1))

    # ----- inference -----
    def _forward(self, b: np.ndarray) -> np.ndarray:
        """L^-1 b. The factor is C-ordered, so its transpose is the Fortran-ordered upper factor
        LAPACK wants: solving with it avoids copying the whole factor on every call."""
        return solve_triangular(self._chol.T, b, trans="T", lower=False, check_finite=False)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Gram^-1 b through the Cholesky factor (two triangular solves)."""
        return solve_triangular(self._chol.T, self._forward(b), lower=False, check_finite=False)

    def mean_and_cross(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (2N,) of w at points and their prior cross-covariance (2N, 2n)."""
        kxo = self.cross(points)
        mean = kxo @ self._alpha if self.n_obs else np.zeros(kxo.shape[0])
        return mean, kxo

    def predict(self, points_en_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (N, 2) in m/s and per-point 2x2 covariance (N, 2, 2) in m^2/s^2."""
        points = np.asarray(points_en_m, dtype=np.float64).reshape(-1, 2)
        mean, kxo = self.mean_and_cross(points)
        origin = np.zeros((1, 2))  # kernels are stationary: the prior variance is the same everywhere
        prior_diag = np.broadcast_to(self.kernel.cov(origin, origin)[0, 0], (len(points), 2, 2))
        if self.n_obs:
            v = self._forward(kxo.T).reshape(-1, len(points), 2)
            cov = prior_diag - np.einsum("kia,kib->iab", v, v)
        else:
            cov = prior_diag
        return mean.reshape(-1, 2), cov

    def stream_mean(self, points_en_m: np.ndarray) -> np.ndarray:
        """Posterior mean of the streamfunction (m^2/s) where the kernel defines one."""
        kernel = self.kernel
        stream_cov = getattr(kernel, "stream_cov", None) or getattr(getattr(kernel, "left", None), "stream_cov", None)
        if stream_cov is None:
            raise ValueError(f"kernel {type(kernel).__name__} has no streamfunction")
        points = np.asarray(points_en_m, dtype=np.float64).reshape(-1, 2)
        if self.n_obs == 0:
            return np.zeros(len(points))
        block = stream_cov(points, self._nodes)
        per_obs = np.stack([np.asarray(block[..., i] @ self._w) for i in range(2)], axis=-1)
        return per_obs.reshape(len(points), -1) @ self._alpha

    def log_marginal_likelihood(self, kernel: Kernel | None = None,
                                noise: DriftNoise | None = None, subset: slice | None = None) -> float:
        """log p(observations | hyperparameters), optionally on a contiguous range of observations."""
        gp = self if subset is None else self.subset(subset)
        if gp.n_obs == 0:
            return 0.0
        chol = cholesky(gp.gram(kernel, noise))
        z = gp._values.reshape(-1)
        a = solve_triangular(chol, z, lower=True)
        return float(-0.5 * a @ a - np.sum(np.log(np.diag(chol))) - 0.5 * len(z) * np.log(2 * np.pi))

    def subset(self, which: slice) -> "FunctionalGP":
        """A GP holding only a contiguous range of this one's observations (no factorisation)."""
        idx = range(self.n_obs)[which]
        out = FunctionalGP(self.kernel, self.noise)
        bounds = self._starts + [self.n_nodes]
        sel = [np.arange(bounds[i], bounds[i + 1]) for i in idx]
        nodes_idx = np.concatenate(sel) if sel else np.empty(0, dtype=int)
        out._nodes = self._nodes[nodes_idx]
        out._weights = self._weights[nodes_idx]
        out._starts = list(np.cumsum([0] + [len(s) for s in sel[:-1]])) if sel else []
        out._values = self._values[list(idx)]
        out._kind = self._kind[list(idx)]
        out._fixed_var = self._fixed_var[list(idx)]
        out._duration = self._duration[list(idx)]
        out._forecast_std = self._forecast_std[list(idx)]
        return out
