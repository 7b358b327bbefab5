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

from agent.estimation.kernels import Kernel

DRIFT, DIRECT = 0, 1
# Kernel entries evaluated at once: 256 kB temporaries stay in cache (and out of the allocator's
# mmap path, where every temporary page-faults), about twice as fast as one big evaluation.
BLOCK_ENTRIES = 1 << 15
MAX_POINTS = 512  # query points per cross-covariance block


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
        self._starts_arr = np.empty(0, dtype=np.intp)
        self._blocks_cache: tuple[int, list] = (-1, [])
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
    def _summer(weights: np.ndarray, starts: np.ndarray) -> sparse.csc_matrix:
        """(observations, nodes) sparse matrix whose row i holds observation i's node weights."""
        owner = np.repeat(np.arange(len(starts)), np.diff(starts, append=len(weights)))
        return sparse.csc_matrix((weights, owner, np.arange(len(weights) + 1)), shape=(len(starts), len(weights)))

    @staticmethod
    def _assemble(kee, ken, knn) -> np.ndarray:
        out = np.empty((2 * kee.shape[0], 2 * kee.shape[1]))
        out[0::2, 0::2], out[0::2, 1::2], out[1::2, 0::2], out[1::2, 1::2] = kee, ken, ken, knn
        return out

    @staticmethod
    def _row_ranges(starts: np.ndarray, n_rows: int, n_cols: int, min_rows: int = 1) -> list[tuple[int, int]]:
        """Contiguous ranges of whole observations (or points) keeping one kernel block of
        (rows, n_cols) near BLOCK_ENTRIES, with at least `min_rows` rows."""
        per_block = max(min_rows, BLOCK_ENTRIES // max(1, n_cols))
        if n_rows <= per_block:
            return [(0, len(starts))]
        first = np.searchsorted(starts, np.arange(0, n_rows, per_block), side="right") - 1
        bounds = np.append(np.unique(first), len(starts))
        return list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))

    def _block_summers(self, n_cols: int) -> list[tuple[int, int, sparse.csc_matrix]]:
        """Observation blocks (lo, hi, their `_summer`) for kernel blocks with `n_cols` columns,
        kept until the next observation or another block shape."""
        if self._blocks_cache[0] != n_cols:
            ends = np.append(self._starts_arr, self.n_nodes)
            blocks = []
            for lo, hi in self._row_ranges(self._starts_arr, self.n_nodes, n_cols):
                qa, qb = int(ends[lo]), int(ends[hi])
                blocks.append((lo, hi, self._summer(self._weights[qa:qb], self._starts_arr[lo:hi] - qa)))
            self._blocks_cache = (n_cols, blocks)
        return self._blocks_cache[1]

    def cross(self, points: np.ndarray, kernel: Kernel | None = None) -> np.ndarray:
        """(2N, 2n) covariance of w at `points` with every observation (before noise).

        The kernel is evaluated nodes-major, a block of whole observations at a time, and each
        block summed over its observations' nodes by a sparse product that reads it in memory
        order. The blocks of these stationary kernels are even in the offset, so
        `parts(nodes, points)` is exactly `parts(points, nodes)` transposed, and every entry is
        summed in node order: the result does not depend on the blocking."""
        kernel = kernel or self.kernel
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.n_obs == 0:
            return np.zeros((2 * len(points), 0))
        if len(points) > MAX_POINTS:
            return np.vstack([self.cross(points[i:i + MAX_POINTS], kernel) for i in range(0, len(points), MAX_POINTS)])
        n = len(points)
        ends = np.append(self._starts_arr, self.n_nodes)
        sums = np.empty((self.n_obs, 3 * n))  # [ee | en | nn] side by side: one sparse product per block
        for lo, hi, summer in self._block_summers(n):
            sums[lo:hi] = summer @ np.concatenate(kernel.parts(self._nodes[ends[lo]:ends[hi]], points), axis=1)
        return self._assemble(sums[:, :n].T, sums[:, n:2 * n].T, sums[:, 2 * n:].T)

    def _functional_gram(self, nodes_a, w_a, starts_a, nodes_b, w_b, starts_b, kernel) -> np.ndarray:
        """(2 n_a, 2 n_b) kernel covariance of functionals a with functionals b, in blocks of a.

        Each entry is summed over b's nodes, then a's, in node order (as `cross`)."""
        summer_b = self._summer(w_b, starts_b)
        nb = len(starts_b)
        ends_a = np.append(starts_a, len(nodes_a))
        out = np.empty((len(starts_a), 3, nb))
        for lo, hi in self._row_ranges(starts_a, len(nodes_a), len(nodes_b), min_rows=32):
            pa, pb = int(ends_a[lo]), int(ends_a[hi])
            summer_a = self._summer(w_a[pa:pb], starts_a[lo:hi] - pa)
            kwb = summer_b @ np.concatenate(kernel.parts(nodes_b, nodes_a[pa:pb]), axis=1)  # (K W_b)^T, 3 parts
            kwb = kwb.reshape(nb, 3, pb - pa).transpose(2, 1, 0).reshape(pb - pa, 3 * nb)
            out[lo:hi] = (summer_a @ kwb).reshape(hi - lo, 3, nb)  # W_a^T (K W_b)
        return self._assemble(out[:, 0], out[:, 1], out[:, 2])

    def gram(self, kernel: Kernel | None = None, noise: DriftNoise | None = None) -> np.ndarray:
        """(2n, 2n) covariance of all observations including their noise."""
        kernel = kernel or self.kernel
        noise = noise or self.noise
        k = self._functional_gram(self._nodes, self._weights, self._starts_arr,
                                  self._nodes, self._weights, self._starts_arr, kernel)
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
        start = np.zeros(1, dtype=np.intp)
        k_new = self._functional_gram(nodes, weights, start, nodes, weights, start, self.kernel)
        r = self._noise_var(np.array([kind]), fixed, np.array([duration_s]), value, self.noise,
                            np.array([forecast_std_m]))
        k_new = k_new + np.diag(r.reshape(-1))
        if self.n_obs:
            k_old = self._functional_gram(self._nodes, self._weights, self._starts_arr,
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
        self._starts_arr = np.asarray(self._starts, dtype=np.intp)
        self._blocks_cache = (-1, [])
        self._nodes = np.vstack([self._nodes, nodes])
        self._weights = np.concatenate([self._weights, weights])
        self._values = np.vstack([self._values, value])
        self._kind = np.append(self._kind, kind)
        self._fixed_var = np.vstack([self._fixed_var, fixed])
        self._duration = np.append(self._duration, duration_s)
        self._forecast_std = np.append(self._forecast_std, forecast_std_m)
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
        summer = self._summer(self._weights, self._starts_arr)
        per_obs = np.stack([(summer @ block[..., i].T).T for i in range(2)], axis=-1)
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
        out._starts = [int(x) for x in np.cumsum([0] + [len(s) for s in sel[:-1]])] if sel else []
        out._starts_arr = np.asarray(out._starts, dtype=np.intp)
        out._values = self._values[list(idx)]
        out._kind = self._kind[list(idx)]
        out._fixed_var = self._fixed_var[list(idx)]
        out._duration = self._duration[list(idx)]
        out._forecast_std = self._forecast_std[list(idx)]
        return out
