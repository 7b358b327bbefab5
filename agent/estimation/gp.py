"""The exact Gaussian process over the current field, conditioned on `Observations`.

Observations (`agent.estimation.observations`: drifts as integrals of the field along a dive,
direct measurements, and the linear unknowns theta of each vehicle's speed scale and heading
bias) are conditioned on exactly: theta adds `F_i Sigma F_j^T` to the Gram matrix, and the
posterior of theta comes from the same factor (`linear_posterior`).

Numerics: the Gram matrix is held as a Cholesky factor. Adding an observation appends a block
row to the factor (O(n^2)) instead of refactoring; changing hyperparameters refactors. Systems
are solved through the factor, never an inverse (only the learning gradient's trace term forms
G^-1 from it: it needs every entry); `cholesky` adds jitter only when a factorisation fails.
Its cost grows with the observations; `agent.estimation.scalable` is the form whose does not.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_solve, solve_triangular

from agent.estimation.kernels import Kernel, as_matrix, with_time
from agent.estimation.noise import DriftNoise
from agent.estimation.observations import (  # noqa: F401  -- DRIFT, DIRECT, cholesky: part of this module's API
    DIRECT, DRIFT, Observations, cholesky, log_density,
)


class FunctionalGP(Observations):
    """Exact GP posterior of w given observations that are weighted sums of w at nodes."""

    def __init__(self, kernel: Kernel, noise: DriftNoise = DriftNoise(), linear_var=()):
        super().__init__(kernel, noise, linear_var)
        self._chol = np.empty((0, 0))
        self._z = np.empty(0)        # L^-1 y, kept so that an added observation extends it
        self._alpha = np.empty(0)

    @property
    def factor(self) -> np.ndarray:
        """Lower Cholesky factor of the Gram matrix (read-only view)."""
        view = self._chol.view()
        view.flags.writeable = False
        return view

    def add(self, nodes, weights, value, *, kind: int = DRIFT, fixed_var_m2=(0.0, 0.0),
            features=None, design=None) -> None:
        """Append one observation, extending the Cholesky factor by its block row.

        `nodes` are (M, 2) east/north or (M, 3) with times; `features` what a drift's error grows
        with (`noise.dive_features`; zeros when omitted); `design` is the (2, P) matrix F of
        the linear unknowns (zeros when omitted). Attributes are rebound to new arrays, never
        written in place, so a `copy()` taken before is unaffected; on an error nothing changes."""
        prepared = self._prepare(nodes, weights, value, kind, fixed_var_m2, features, design)
        nodes, weights, value, kind, fixed, feats, f_new = prepared
        start = np.zeros(1, dtype=np.intp)
        k_new = self._functional_gram(nodes, weights, start, nodes, weights, start, self.kernel)
        r = self._noise_var(np.array([kind]), fixed, feats, value, self.noise)
        k_new = k_new + np.diag(r.reshape(-1))
        if self.n_linear:
            k_new = k_new + self._linear_gram(f_new, f_new)
        if self.n_obs:
            # observations the new one is uncorrelated with add nothing to its row of the factor
            first = 0 if self.n_linear else self.first_correlated(nodes[:, 2])
            q = int(np.append(self._starts_arr, self.n_nodes)[first])
            k_old = self._functional_gram(self._nodes[q:], self._weights[q:], self._starts_arr[first:] - q,
                                          nodes, weights, start, self.kernel)
            if self.n_linear:
                k_old = k_old + self._linear_gram(self._design, f_new)
            l12 = self._forward(k_old, first) if first < self.n_obs else np.zeros((0, 2))
            l22 = cholesky(k_new - l12.T @ l12)
            n, s = self._chol.shape[0], 2 * first
            chol = np.empty((n + 2, n + 2))
            chol[:n, :n] = self._chol
            chol[:n, n:] = 0.0
            chol[n:, :s] = 0.0
            chol[n:, s:n] = l12.T
            chol[n:, n:] = l22
            # the forward half of Gram^-1 y grows by the new rows alone: L z = y, block-wise
            z = np.concatenate([self._z, solve_triangular(l22, value.reshape(-1) - l12.T @ self._z[s:], lower=True)])
        else:
            chol = cholesky(k_new)
            z = solve_triangular(chol, value.reshape(-1), lower=True)
        self._store(*prepared)
        self._chol = chol
        self._z = z
        self._alpha = solve_triangular(chol.T, z, lower=False, check_finite=False)

    def with_hyperparameters(self, kernel: Kernel, noise: DriftNoise, linear_var=None) -> "FunctionalGP":
        """A new GP with another kernel, noise (and linear prior), the Gram matrix refactored once."""
        out = self.copy()
        out.kernel, out.noise = kernel, noise
        if linear_var is not None:
            out.linear_var = np.asarray(linear_var, dtype=np.float64).reshape(self.n_linear)
        out._kept.blocks = (-1, [])
        if self.n_obs:
            out._chol = cholesky(out.gram())
            out._z = out._forward(out._values.reshape(-1))
            out._alpha = solve_triangular(out._chol.T, out._z, lower=False, check_finite=False)
        return out

    # ----- inference -----
    def _upper(self, start: int) -> np.ndarray:
        """The upper factor L^T of observations `start`.. in the Fortran order LAPACK wants. The
        factor is C-ordered, so the whole one is its transpose, never copied; a trailing block
        is copied once and kept while the factor stays the same (EM solves with it repeatedly)."""
        if start == 0:
            return self._chol.T
        kept = self._kept.upper
        if kept is None or kept[0] is not self._chol or kept[1] != start:
            kept = self._kept.upper = (self._chol, start, np.asfortranarray(self._chol[2 * start:, 2 * start:].T))
        return kept[2]

    def _forward(self, b: np.ndarray, start: int = 0) -> np.ndarray:
        """L^-1 b; with `start`, b and the result are the rows of observations `start`.. (b is 0 before)."""
        return solve_triangular(self._upper(start), b, trans="T", lower=False, check_finite=False)

    def solve(self, b: np.ndarray, start: int = 0) -> np.ndarray:
        """Gram^-1 b through the Cholesky factor (two triangular solves).

        With `start`, b holds only the rows of observations `start`.. (it is 0 before them, as a
        covariance with observations beyond the kernel's horizon is), and so does the result:
        for c also 0 there, `c @ solve(b, start)` is c Gram^-1 b at the cost of the trailing block."""
        u = self._upper(start)
        return solve_triangular(u, self._forward(b, start), lower=False, check_finite=False)

    def mean_and_cross(self, points: np.ndarray, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (2N,) of w at points and their prior cross-covariance (2N, 2(n - start))
        with the observations from `start` on (pass `first_correlated`: the rest is exactly 0)."""
        kxo = self.cross(points, start=start)
        mean = kxo @ self._alpha[2 * start:] if self.n_obs > start else np.zeros(kxo.shape[0])
        return mean, kxo

    def moments(self, pts: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """GP posterior of U = [w at `pts` ((M, 3) with times); theta] (EM's unknowns of one dive):
        mu (2M+P,), Sigma A^T and A Sigma A^T for the dive's design A = [C, F] (2, 2M+P)."""
        p = self.n_linear
        first = 0 if p else self.first_correlated(pts[:, 2])   # the linear unknowns touch every drift
        mu, kpo = self.mean_and_cross(pts, first)
        m2 = 2 * len(pts)
        k_uu_at = np.empty((m2 + p, 2))
        k_uu_at[:m2] = as_matrix(self.kernel.cov(pts, pts)) @ a[:, :m2].T
        if p:
            k_uu_at[m2:] = self.linear_var[:, None] * a[:, m2:].T
            kpo = np.vstack([kpo, self.linear_cross()])
            mu = np.concatenate([mu, self.linear_posterior()[0]])
        sigma_at = k_uu_at - kpo @ self.solve(kpo.T @ a.T, first) if self.n_obs > first else k_uu_at
        return mu, sigma_at, a @ sigma_at

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (N, 2) in m/s and per-point 2x2 covariance (N, 2, 2) in m^2/s^2."""
        points = with_time(points)
        first = self.first_correlated(points[:, 2])
        mean, kxo = self.mean_and_cross(points, first)
        cov = self.kernel.diag(points)
        if self.n_obs > first:
            v = self._forward(kxo.T, first).reshape(-1, len(points), 2)
            cov = cov - np.einsum("kia,kib->iab", v, v)
        return mean.reshape(-1, 2), cov

    def linear_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (P,) and covariance (P, P) of the linear unknowns."""
        prior = np.diag(self.linear_var)
        if not self.n_obs or not self.n_linear:
            return np.zeros(self.n_linear), prior
        sf = self.linear_cross()
        v = self._forward(sf.T)
        return sf @ self._alpha, prior - v.T @ v

    def stream_mean(self, points: np.ndarray) -> np.ndarray:
        """Posterior mean of the streamfunction (m^2/s) where the kernel defines one."""
        points = with_time(points)
        if self.n_obs == 0:
            self.kernel.stream_cov(points[:1], points[:1])  # raises for kernels without one
            return np.zeros(len(points))
        block = self.kernel.stream_cov(points, self._nodes)
        summer = self._summer(self._weights, self._starts_arr)
        per_obs = np.stack([(summer @ block[..., i].T).T for i in range(2)], axis=-1)
        return per_obs.reshape(len(points), -1) @ self._alpha

    def log_marginal_likelihood(self, kernel: Kernel | None = None, noise: DriftNoise | None = None,
                                subset: slice | None = None, linear_var=None) -> float:
        """log p(observations | hyperparameters), optionally on a contiguous range of observations."""
        gp = self if subset is None else self.subset(subset)
        if gp.n_obs == 0:
            return 0.0
        return log_density(cholesky(gp.gram(kernel, noise, linear_var)), gp._values.reshape(-1))[0]

    def log_marginal_likelihood_and_grad(self, kernel: Kernel | None = None,
                                         noise: DriftNoise | None = None) -> tuple[float, np.ndarray]:
        """`log_marginal_likelihood` and its exact gradient with respect to the kernel's theta then
        the noise's (log-parameters): d/d theta = 1/2 tr((alpha alpha^T - G^-1) dG/d theta),
        alpha = G^-1 y. G^-1 itself comes from the Cholesky factor (the trace needs all of it);
        the trace is summed over node pairs, S^T (alpha alpha^T - G^-1) S against each kernel
        derivative (S: observations' node weights), a block of node rows at a time."""
        kernel = kernel or self.kernel
        noise = noise or self.noise
        nk = kernel.n_params
        grad = np.zeros(nk + noise.n_params)
        if self.n_obs == 0:
            return 0.0, grad
        chol = cholesky(self.gram(kernel, noise))
        y = self._values.reshape(-1)
        lml, a = log_density(chol, y)
        alpha = solve_triangular(chol.T, a, lower=False, check_finite=False)
        w = np.outer(alpha, alpha)
        w -= cho_solve((chol, True), np.eye(len(y)), check_finite=False)
        summer = self._dense_summer()
        ws = [m @ summer for m in (w[0::2, 0::2], w[0::2, 1::2] + w[1::2, 0::2], w[1::2, 1::2])]
        for lo, hi in self._dense_row_blocks():
            s_t = summer[:, lo:hi].T
            m = [s_t @ x for x in ws]   # (S^T W S) rows lo:hi, part by part
            k = -1
            for k, d in enumerate(kernel.parts_grads(self._node_offsets(lo, hi))):
                grad[k] += 0.5 * sum(float(np.vdot(mi, di)) for mi, di in zip(m, d))
            if k + 1 != nk:
                raise ValueError(f"kernel {type(kernel).__name__} has {nk} parameters but {k + 1} derivatives")
        drift = (self._kind == DRIFT)[:, None]
        drift_m = np.hypot(self._values[:, 0], self._values[:, 1])
        w_diag = np.diag(w).reshape(-1, 2)
        for j, dr in enumerate(noise.var_m2_log_grads(self._features, drift_m)):
            grad[nk + j] = 0.5 * float(np.sum(w_diag * np.where(drift, dr[:, None], 0.0)))
        return lml, grad

    def subset(self, which: slice) -> "FunctionalGP":
        """A GP holding only a contiguous range of this one's observations (not factorised)."""
        return self._subset_into(FunctionalGP(self.kernel, self.noise, self.linear_var), which)
