"""What a GP over the current field is told: observations that are weighted sums of the field.

Every observation is a weighted sum of the field at a few nodes, `sum_q weight_q w(node_q)`,
plus Gaussian noise: a drift is the time integral of the current along a dive (weights are
segment durations; each node is (east, north, time)), a direct measurement (ADCP, mooring) or
one of the paper's pseudo-targets is a single node of weight 1. Covariances between
observations are the kernel's blocks summed with those weights, so the GP never needs to know
which is which.

Optionally the observations also depend linearly on a few global Gaussian unknowns theta
(each vehicle's speed-scale error and heading bias): observation i is `sum_q w_q w(node_q) +
F_i theta + noise`, theta ~ N(0, diag(linear_var)).

`Observations` holds them (arrays never modified in place once stored, so copies share them)
and evaluates the kernel on them: cross-covariances with query points, the Gram matrix, each
a block of nodes at a time. The GPs that condition on them are `gp.FunctionalGP` (exact, one
Cholesky factor) and `scalable.ScalableGP` (cost bounded in the number of observations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.linalg import solve_triangular

from agent.estimation.kernels import Kernel, Offsets, with_time
from agent.estimation.noise import DriftNoise

DRIFT, DIRECT = 0, 1
# Kernel entries evaluated at once: 256 kB temporaries stay in cache (and out of the allocator's
# mmap path, where every temporary page-faults), about twice as fast as one big evaluation.
BLOCK_ENTRIES = 1 << 15
MAX_POINTS = 512  # query points per cross-covariance block
DENSE_BLOCK_ENTRIES = 1 << 16   # ... evaluated this many node pairs at a time (512 kB per array)
DENSE_GRAM_NODES = 1500  # up to this many nodes the Gram matrix is one dense product
KEPT_OFFSET_ENTRIES = 1 << 19  # node pairs whose offsets a learning window keeps (~7 arrays: <= 30 MB)


def log_density(chol: np.ndarray, z: np.ndarray) -> tuple[float, np.ndarray]:
    """(log N(z; 0, L L^T), L^-1 z) from the lower Cholesky factor L."""
    a = solve_triangular(chol, z, lower=True)
    return float(-0.5 * a @ a - np.sum(np.log(np.diag(chol))) - 0.5 * len(z) * np.log(2 * np.pi)), a


def cholesky(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric PSD matrix, adding jitter only when needed."""
    scale = max(float(np.mean(np.diag(a))), 1e-300) if a.size else 1.0
    for jitter in (0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4):
        try:
            return np.linalg.cholesky(a + (jitter * scale) * np.eye(a.shape[0]) if jitter else a)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError(f"matrix of size {a.shape[0]} is not positive definite even with jitter")


@dataclass
class _Kept:
    """A GP's working caches (not state: each is checked against what it was built from, or reset
    when that changes; none changes a number). Named by the method that keeps it."""

    blocks: tuple = (-1, [])          # `_block_summers`: (n_cols, [(lo, hi, summer)])
    time_range: tuple | None = None   # `first_correlated`: (nodes, observations' first and last times)
    dense: tuple | None = None        # `_dense_summer`: (weights, summer), only while `offsets` is kept
    time_caches: tuple | None = None  # `_time_caches`: (kernel, nodes, first, times, caches)
    upper: tuple | None = None        # `_upper`: (factor, start, its trailing upper block)
    offsets: dict | None = None       # `_node_offsets`: {(lo, hi): Offsets}, set by `keeping_offsets`

    def for_copy(self) -> "_Kept":
        """A copy shares the observations' caches; one user's work (EM, a learning) starts afresh."""
        return _Kept(self.blocks, self.time_range, self.dense)


class Observations:
    """Observations of the field and the kernel evaluated on them (module docstring).

    Arrays are never modified in place once stored (every update builds new ones), so `copy()`
    is cheap and a copy is fully independent of the original.
    """

    def __init__(self, kernel: Kernel, noise: DriftNoise = DriftNoise(), linear_var=()):
        self.kernel = kernel
        self.noise = noise
        self.linear_var = np.asarray(linear_var, dtype=np.float64).reshape(-1)
        p = len(self.linear_var)
        self._nodes = np.empty((0, 3))
        self._weights = np.empty(0)
        self._starts_arr = np.empty(0, dtype=np.intp)
        self._values = np.empty((0, 2))
        self._kind = np.empty(0, dtype=int)
        self._fixed_var = np.empty((0, 2))  # GPS variance for drifts, std^2 for direct ones
        self._features = np.empty((0, noise.n_features))   # what each drift's error grows with (noise.FEATURES)
        self._design = np.empty((0, 2, p))  # F_i per observation
        self._kept = _Kept()

    def copy(self):
        """An independent copy with the same observations (arrays are shared read-only)."""
        out = object.__new__(type(self))
        out.__dict__ = dict(self.__dict__, _kept=self._kept.for_copy())
        return out

    def keeping_offsets(self):
        """A copy that keeps its nodes' pairwise offsets across Gram evaluations, for evaluating
        the same observations at many hyperparameters (learning); only while the node pairs are
        at most KEPT_OFFSET_ENTRIES. The Gram matrices are the same numbers either way."""
        out = self.copy()
        if self.n_nodes * self.n_nodes <= KEPT_OFFSET_ENTRIES:
            out._kept.offsets = {}
        return out

    def _dense_row_blocks(self) -> list[tuple[int, int]]:
        """Ranges of node rows whose kernel block against every node has ~DENSE_BLOCK_ENTRIES entries."""
        rows = max(1, DENSE_BLOCK_ENTRIES // max(1, self.n_nodes))
        return [(lo, min(self.n_nodes, lo + rows)) for lo in range(0, self.n_nodes, rows)]

    def _node_offsets(self, lo: int, hi: int) -> Offsets:
        """Offsets of nodes lo:hi against every node (kept if `keeping_offsets` asked for it)."""
        kept = self._kept.offsets
        if kept is None:
            return Offsets(self._nodes[lo:hi], self._nodes)
        off = kept.get((lo, hi))
        if off is None:
            off = kept[(lo, hi)] = Offsets(self._nodes[lo:hi], self._nodes)
        return off

    # ----- data -----
    @property
    def n_obs(self) -> int:
        return len(self._starts_arr)

    @property
    def n_nodes(self) -> int:
        return len(self._weights)

    @property
    def n_linear(self) -> int:
        return len(self.linear_var)

    @property
    def values(self) -> np.ndarray:
        """(n, 2) observed values."""
        return self._values.copy()

    @property
    def latest_time_s(self) -> float:
        """Largest node time (0 without observations)."""
        return float(self._nodes[:, 2].max()) if self.n_nodes else 0.0

    def first_correlated(self, times, kernel: Kernel | None = None) -> int:
        """Index of the first observation the kernel correlates with any of `times` (s): every
        earlier one is further in time from all of them than the kernel's horizon, so its
        covariance with them is exactly 0 (n_obs if none correlates; 0 for a static kernel)."""
        horizon = (kernel or self.kernel).horizon_s
        if self.n_obs == 0 or not np.isfinite(horizon):
            return 0
        kept = self._kept.time_range
        if kept is None or kept[0] is not self._nodes:
            t = self._nodes[:, 2]
            kept = self._kept.time_range = (self._nodes, np.minimum.reduceat(t, self._starts_arr),
                                            np.maximum.reduceat(t, self._starts_arr))
        times = np.asarray(times, dtype=np.float64)
        live = (kept[2] >= times.min() - horizon) & (kept[1] <= times.max() + horizon)
        return int(np.argmax(live)) if live.any() else self.n_obs

    @staticmethod
    def _noise_var(kind, fixed_var, features, values, noise: DriftNoise) -> np.ndarray:
        """(n, 2) per-axis noise variance of observations."""
        drift_m = np.hypot(values[:, 0], values[:, 1])
        drift_var = fixed_var + noise.extra_var_m2(features, drift_m)[:, None]
        return np.where((kind == DRIFT)[:, None], drift_var, fixed_var)

    def _linear_gram(self, design_a: np.ndarray, design_b: np.ndarray, linear_var=None) -> np.ndarray:
        """(2 n_a, 2 n_b) covariance F_a Sigma F_b^T of the linear unknowns' contribution."""
        var = self.linear_var if linear_var is None else linear_var
        fa, fb = design_a.reshape(-1, len(var)), design_b.reshape(-1, len(var))
        return (fa * var) @ fb.T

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
        if self._kept.blocks[0] != n_cols:
            ends = np.append(self._starts_arr, self.n_nodes)
            blocks = []
            for lo, hi in self._row_ranges(self._starts_arr, self.n_nodes, n_cols):
                qa, qb = int(ends[lo]), int(ends[hi])
                blocks.append((lo, hi, self._summer(self._weights[qa:qb], self._starts_arr[lo:hi] - qa)))
            self._kept.blocks = (n_cols, blocks)
        return self._kept.blocks[1]

    def _dense_summer(self) -> np.ndarray:
        """(observations, nodes) dense weights matrix; kept with the observations it was built for
        only by a copy `keeping_offsets` (learning reads it at every evaluation; the estimate
        itself needs it once per refactoring)."""
        cached = self._kept.dense
        if cached is not None and cached[0] is self._weights:
            return cached[1]
        dense = self._summer(self._weights, self._starts_arr).toarray()
        if self._kept.offsets is not None:
            self._kept.dense = (self._weights, dense)
        return dense

    def cross(self, points: np.ndarray, kernel: Kernel | None = None, start: int = 0) -> np.ndarray:
        """(2N, 2(n - start)) covariance of w at `points` ((N, 2) or (N, 3) with times) with the
        observations from `start` on (`first_correlated` says which ones can be nonzero).

        The kernel is evaluated nodes-major, a block of whole observations at a time, and each
        block summed over its observations' nodes by a sparse product that reads it in memory
        order. The blocks of these stationary kernels are even in the offset, so
        `parts(nodes, points)` is exactly `parts(points, nodes)` transposed, and every entry is
        summed in node order: the result does not depend on the blocking."""
        kernel = kernel or self.kernel
        points = with_time(points)
        if self.n_obs == start:
            return np.zeros((2 * len(points), 0))
        if len(points) > MAX_POINTS:
            return np.vstack([self.cross(points[i:i + MAX_POINTS], kernel, start)
                              for i in range(0, len(points), MAX_POINTS)])
        n = len(points)
        ends = np.append(self._starts_arr, self.n_nodes)
        blocks = self._block_summers(n)
        first = next(i for i, (_, hi, _) in enumerate(blocks) if hi > start)
        base = blocks[first][0]
        caches = self._time_caches(kernel, points[:, 2], blocks, first)
        sums = np.empty((self.n_obs - base, 3 * n))  # [ee | en | nn] side by side: one sparse product per block
        for (lo, hi, summer), cache in zip(blocks[first:], caches):
            off = Offsets(self._nodes[ends[lo]:ends[hi]], points)
            for j, part in enumerate(kernel.parts_at(off, cache)):
                sums[lo - base:hi - base, j * n:(j + 1) * n] = summer @ part
        sums = sums[start - base:]
        return self._assemble(sums[:, :n].T, sums[:, n:2 * n].T, sums[:, 2 * n:].T)

    def _time_caches(self, kernel: Kernel, times: np.ndarray, blocks, first: int) -> list:
        """The kernel's time caches for node blocks `first`.. against query `times`, kept while
        the kernel, the nodes and the times stay the same: EM evaluates one dive's times again
        and again at moving positions, and only the spatial part has to be recomputed."""
        kept = self._kept.time_caches
        if kept is not None and kept[0] is kernel and kept[1] is self._nodes and kept[2] == first \
                and np.array_equal(kept[3], times):
            return kept[4]
        if type(kernel).time_cache is Kernel.time_cache:   # nothing in time to keep
            return [None] * (len(blocks) - first)
        ends = np.append(self._starts_arr, self.n_nodes)
        at = np.column_stack([np.zeros((len(times), 2)), times])
        caches = [kernel.time_cache(Offsets(self._nodes[ends[lo]:ends[hi]], at)) for lo, hi, _ in blocks[first:]]
        self._kept.time_caches = (kernel, self._nodes, first, times.copy(), caches)
        return caches

    def linear_cross(self) -> np.ndarray:
        """(P, 2n) prior covariance of the linear unknowns with every observation: Sigma F^T."""
        return self.linear_var[:, None] * self._design.reshape(-1, self.n_linear).T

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

    def gram(self, kernel: Kernel | None = None, noise: DriftNoise | None = None, linear_var=None) -> np.ndarray:
        """(2n, 2n) covariance of all observations including their noise."""
        kernel = kernel or self.kernel
        noise = noise or self.noise
        if self.n_nodes <= DENSE_GRAM_NODES:  # learning calls this often on small windows: one dense product
            summer = self._dense_summer()
            left = np.zeros((3, summer.shape[0], self.n_nodes))   # W K, part by part
            for lo, hi in self._dense_row_blocks():   # row blocks: the kernel's arrays stay small
                w = np.ascontiguousarray(summer[:, lo:hi])
                off = self._node_offsets(lo, hi)
                for acc, part in zip(left, kernel.parts_at(off, kernel.time_cache(off))):
                    acc += w @ part
            k = self._assemble(*(acc @ summer.T for acc in left))
        else:
            k = self._functional_gram(self._nodes, self._weights, self._starts_arr,
                                      self._nodes, self._weights, self._starts_arr, kernel)
        r = self._noise_var(self._kind, self._fixed_var, self._features, self._values, noise)
        k[np.diag_indices_from(k)] += r.reshape(-1)   # in place: k is this call's own array
        if self.n_linear:
            k += self._linear_gram(self._design, self._design, linear_var)
        return k

    def _prepare(self, nodes, weights, value, kind, fixed_var_m2, features, design) -> tuple:
        """One observation's arrays, checked (ValueError naming what is wrong)."""
        nodes = with_time(nodes)
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        value = np.asarray(value, dtype=np.float64).reshape(1, 2)
        fixed = np.asarray(fixed_var_m2, dtype=np.float64).reshape(1, 2)
        f_new = np.zeros((1, 2, self.n_linear)) if design is None else \
            np.asarray(design, dtype=np.float64).reshape(1, 2, self.n_linear)
        if len(nodes) != len(weights) or len(nodes) == 0:
            raise ValueError(f"observation needs matching nodes and weights, got {len(nodes)} and {len(weights)}")
        if not (np.all(np.isfinite(nodes)) and np.all(np.isfinite(weights)) and np.all(np.isfinite(value))
                and np.all(np.isfinite(f_new))):
            raise ValueError("observation has non-finite nodes, weights, value or design")
        width = self.noise.n_features
        feats = np.zeros((1, width)) if features is None else np.asarray(features, dtype=np.float64).reshape(1, width)
        return nodes, weights, value, kind, fixed, feats, f_new

    def add(self, nodes, weights, value, *, kind: int = DRIFT, fixed_var_m2=(0.0, 0.0),
            features=None, design=None) -> None:
        """Append one observation, conditioning nothing (a GP's `add` also extends its factor):
        `nodes` (M, 2) east/north or (M, 3) with times; `features` what a drift's error grows
        with (`noise.dive_features`; zeros when omitted); `design` the (2, P) matrix F of the
        linear unknowns (zeros when omitted). ValueError naming what is wrong."""
        self._store(*self._prepare(nodes, weights, value, kind, fixed_var_m2, features, design))

    def _store(self, nodes, weights, value, kind, fixed, feats, f_new) -> None:
        """Append a `_prepare`d observation (attributes rebound to new arrays, never written in place)."""
        self._starts_arr = np.append(self._starts_arr, self.n_nodes).astype(np.intp)
        self._kept.blocks = (-1, [])
        self._nodes = np.vstack([self._nodes, nodes])
        self._weights = np.concatenate([self._weights, weights])
        self._values = np.vstack([self._values, value])
        self._kind = np.append(self._kind, kind)
        self._fixed_var = np.vstack([self._fixed_var, fixed])
        self._features = np.vstack([self._features, feats])
        self._design = np.concatenate([self._design, f_new])

    def extended(self, noise=None, linear_var=()):
        """A copy holding a new vehicle: `linear_var` appends linear unknowns (every stored design
        gets zero columns for them) and `noise` replaces the noise model by one that gives every
        stored observation the same variance (its feature rows padded with zeros: the first
        noise part). Neither changes the Gram matrix, so the factor is kept as it is."""
        out = self.copy()
        extra = np.asarray(linear_var, dtype=np.float64).reshape(-1)
        if len(extra):
            out.linear_var = np.concatenate([self.linear_var, extra])
            out._design = np.concatenate([self._design, np.zeros((self.n_obs, 2, len(extra)))], axis=2)
        if noise is not None:
            pad = noise.n_features - self._features.shape[1]
            if pad < 0:
                raise ValueError(f"noise model reads {noise.n_features} features, the observations carry more")
            out.noise = noise
            out._features = np.hstack([self._features, np.zeros((self.n_obs, pad))])
        return out

    def _subset_into(self, out, which: slice):
        """`out` (an empty GP of any kind) given a contiguous range of this one's observations."""
        idx = list(range(self.n_obs)[which])
        bounds = np.append(self._starts_arr, self.n_nodes)
        sel = [np.arange(bounds[i], bounds[i + 1]) for i in idx]
        nodes_idx = np.concatenate(sel) if sel else np.empty(0, dtype=int)
        out._nodes = self._nodes[nodes_idx]
        out._weights = self._weights[nodes_idx]
        out._starts_arr = np.cumsum([0] + [len(s) for s in sel[:-1]]).astype(np.intp) if sel else out._starts_arr
        out._values, out._kind, out._fixed_var, out._features, out._design = (
            a[idx] for a in (self._values, self._kind, self._fixed_var, self._features, self._design))
        return out
