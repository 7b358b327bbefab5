"""The GP whose cost per observation does not grow: a basis for what never forgets, a horizon for the rest.

The kernel is split into `K = K_long + K_short` (`split_kernel`): the terms a basis holds (with
an infinite horizon: a static field, a steady part; and the oscillators: the tidal and inertial
terms) and the terms that vanish beyond a finite horizon (a field times a coherence factor).

- `K_long` in a finite basis: inducing points Z_j on a grid per term (spacing half its length
  scale, 1.5 length scales beyond the data), f_j(x) = K_j(x, Z_j) L_j^-T v_j, v_j ~ N(0, I),
  L_j L_j^T = K_j(Z_j, Z_j) (the deterministic training conditional, DTC, whitened). Query points
  keep their exact prior variance (DTC, not the subset of regressors): far from the grid an
  estimate reverts to the prior, as the exact GP's does.
- An oscillator `space * Oscillation(period, tau)` as phi(x) (a(t) cos wt + b(t) sin wt), each
  amplitude a Matern-3/2 state (value, rate) with the Gaussian envelope's curvature, carried
  between observations by the Kalman filter's prediction step (`_advance`; `Basis`).
- The linear unknowns theta (each vehicle's speed-scale error and heading bias) with the basis
  coefficients form one vector of global Gaussian unknowns beta = [v; theta].
- `K_short` exactly: with the noise, G = S K_short S^T + R, whose Cholesky factor L has a block
  row per observation that is zero before the first observation within the horizon (time
  order): only those rows are kept.

So y = S f_short + H beta + eps, H_i = [S_i K_long(nodes_i, Z) L_Z^-T, F_i]. With z = L^-1 y and
V = L^-1 H, the posterior of beta is N(Lambda^-1 eta, Lambda^-1), Lambda = Sigma_beta^-1 + V^T V,
eta = V^T z (the information form: one observation adds its two rows of V, O(P^2)), and at
query points (a their short cross-covariance with the observations, h their basis loadings)

    mean = a G^-1 (y - H beta_hat) + h beta_hat,
    cov  = K_short + (K_long - h h^T) - a G^-1 a^T + Q Lambda^-1 Q^T,     Q = h - a G^-1 H.

Every product with G^-1 needs only the trailing block of L from the first observation within
the query's horizon (docs/estimation.md, "A finite horizon in time"), and EM's M-step needs
them times its 2-column design only. An update costs what the observations within the horizon
cost plus O(P^2 + P^3 / 3) for the basis, however many observations there are. With no term
that never forgets this is the exact GP; with no finite-horizon term it is the DTC of the
static field. Changing hyperparameters (or a grid that must grow) refactors: O(n).
docs/estimation.md, "Cost that does not grow", has the derivation and the approximations.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_solve, lapack, solve_triangular

from agent.estimation.basis import Basis, oscillator, split_kernel
from agent.estimation.gp import DRIFT, FunctionalGP, cholesky
from agent.estimation.kernels import Kernel, as_matrix, with_time
from agent.estimation.noise import DriftNoise
from agent.estimation.observations import MAX_POINTS, Observations

GRID_GROWTH = 0.25        # a grid that must grow takes this share of the data's extent more on each side


class ScalableGP(Observations):
    """GP posterior of w given observations, at a cost per observation bounded in their number
    (module docstring). The same interface as the exact `FunctionalGP`; `subset` gives an exact
    one (learning works on a recent window)."""

    def __init__(self, kernel: Kernel, noise: DriftNoise = DriftNoise(), linear_var=()):
        super().__init__(kernel, noise, linear_var)
        self._long, self._short = split_kernel(kernel)
        self._basis: Basis | None = None
        self._reset()

    @classmethod
    def from_observations(cls, store: Observations) -> "ScalableGP":
        """The scalable form of a GP's observations (factorised afresh)."""
        out = store._subset_into(cls(store.kernel, store.noise, store.linear_var), slice(None))
        out._refactor()
        return out

    @property
    def basis_size(self) -> int:
        """Coefficients of the terms that never forget (2 per inducing point)."""
        return 0 if self._basis is None else self._basis.size

    # ----- the factor: rows of L, z = L^-1 y, V = L^-1 H, Lambda, eta -----
    def _reset(self) -> None:
        self._first = np.empty(0, dtype=np.intp)     # first observation within the horizon of each
        self._rows: list = []                        # L[i, first_i : i + 1] as (2, 2 (i - first_i + 1))
        self._vrows: list = []                       # V[i] as (2, P)
        self._z = np.empty(0)
        p = self._p
        self._lam = np.diag(np.concatenate([np.ones(p - self.n_linear), 1.0 / self.linear_var]))
        self._eta = np.zeros(p)
        self._tail = (0, np.empty((0, 0)), np.empty((0, p)))   # (t0, L[t0:, t0:], V[t0:]) of the factored rows
        self._state_time_s = -math.inf                         # the time (Lambda, eta) are the state at
        self._solved()

    def _advance(self, time_s: float) -> None:
        """(Lambda, eta) carried to `time_s`, the Kalman filter's prediction step: each oscillator
        amplitude's (value, rate / lambda), lambda = 1 / tau, moves by the Matern-3/2 transition
        A = e^-x [[1 + x, x], [-x, 1 - x]], x = lambda dt, and gains Q = I - A A^T; through the
        covariance (Cholesky inverses, P^3 for the few tens of unknowns the basis holds)."""
        dt = time_s - self._state_time_s
        rates = self._basis.rates if self._basis is not None else np.zeros(0)
        v = np.flatnonzero(rates)
        if math.isfinite(dt) and dt > 0 and len(v):
            d = self._rate_index(v)
            x = rates[v] * dt
            e = np.exp(-x)
            a = np.stack([[e * (1 + x), e * x], [-e * x, e * (1 - x)]])      # (2, 2, n)
            c = cholesky(self._lam)
            cov, info = lapack.dpotri(c, lower=1)
            cov = np.tril(cov) + np.tril(cov, -1).T
            mean = cho_solve((c, True), self._eta)
            for m in (cov, cov.T):                       # rows, then columns: A cov A^T
                top, bottom = m[v].copy(), m[d].copy()
                m[v] = a[0, 0][:, None] * top + a[0, 1][:, None] * bottom
                m[d] = a[1, 0][:, None] * top + a[1, 1][:, None] * bottom
            mv, md = mean[v].copy(), mean[d].copy()
            mean[v], mean[d] = a[0, 0] * mv + a[0, 1] * md, a[1, 0] * mv + a[1, 1] * md
            q = np.eye(2)[:, :, None] - np.einsum("ikn,jkn->ijn", a, a)
            cov[v, v] += q[0, 0]
            cov[d, d] += q[1, 1]
            cov[v, d] += q[0, 1]
            cov[d, v] += q[1, 0]
            c = cholesky(cov)
            lam, info = lapack.dpotri(c, lower=1)
            self._lam = np.tril(lam) + np.tril(lam, -1).T
            self._eta = self._lam @ mean
        self._state_time_s = max(self._state_time_s, time_s)

    def _rate_index(self, v: np.ndarray) -> np.ndarray:
        """The rate coefficient of each oscillator value coefficient `v` (2m on, in its term's block)."""
        out = np.empty_like(v)
        start = 0
        for t, z in zip(self._basis.terms, self._basis.grids):
            m = 2 * len(z)
            size = 4 * m if oscillator(t) else m
            inside = (v >= start) & (v < start + size)
            out[inside] = v[inside] + 2 * m
            start += size
        return out

    @property
    def _p(self) -> int:
        return (self._basis.size if self._basis is not None else 0) + self.n_linear

    @property
    def _k(self) -> int:
        """Observations factorised so far."""
        return len(self._first)

    def _solved(self) -> None:
        """The posterior of beta from Lambda and eta, and fresh query caches."""
        self._cl = cholesky(self._lam) if self._p else np.empty((0, 0))
        self._beta = cho_solve((self._cl, True), self._eta) if self._p else np.empty(0)
        self._queries: dict = {}

    def _refactor(self) -> None:
        """Every stored observation factorised afresh (new hyperparameters, a grid that must grow),
        the grids laid around the data with GRID_GROWTH to spare."""
        if self._long and self.n_obs:
            lo, hi = self._nodes[:, :2].min(axis=0), self._nodes[:, :2].max(axis=0)
            grow = GRID_GROWTH * (hi - lo)
            self._basis = Basis.around(self._long, lo - grow, hi + grow)
        self._reset()
        self._times = self._obs_times()
        for i in range(self.n_obs):
            self._factor_next(i)
        self._solved()

    def _obs_times(self) -> tuple[np.ndarray, np.ndarray]:
        t = self._nodes[:, 2]
        if not self.n_obs:
            return np.empty(0), np.empty(0)
        return np.minimum.reduceat(t, self._starts_arr), np.maximum.reduceat(t, self._starts_arr)

    def _obs(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        ends = np.append(self._starts_arr, self.n_nodes)
        return self._nodes[ends[i]:ends[i + 1]], self._weights[ends[i]:ends[i + 1]]

    def _window_of(self, i: int) -> int:
        """First of the observations before `i` that the short terms correlate with observation i."""
        if self._short is None or i == 0:
            return i
        lo, hi = self._times
        h = self._short.horizon_s
        live = (hi[:i] >= lo[i] - h) & (lo[:i] <= hi[i] + h)
        return int(np.argmax(live)) if live.any() else i

    def _factor_next(self, i: int) -> None:
        """Extend the factor by stored observation i (i == the observations factorised so far)."""
        self._advance(float(self._times[1][i]))
        nodes, weights = self._obs(i)
        one = np.zeros(1, dtype=np.intp)
        sl = slice(i, i + 1)
        r = self._noise_var(self._kind[sl], self._fixed_var[sl], self._features[sl], self._values[sl], self.noise)
        k_new = np.diag(r.reshape(-1))
        if self._short is not None:
            k_new = k_new + self._functional_gram(nodes, weights, one, nodes, weights, one, self._short)
        f = self._window_of(i)
        h = np.hstack([self._basis.observe(nodes, weights) if self._basis is not None else np.zeros((2, 0)),
                       self._design[i]])
        y = self._values[i]
        if f < i:
            ends = np.append(self._starts_arr, self.n_nodes)
            q, qi = int(ends[f]), int(ends[i])
            k_old = self._functional_gram(self._nodes[q:qi], self._weights[q:qi], self._starts_arr[f:i] - q,
                                          nodes, weights, one, self._short)
            lower, v_tail = self._trailing(f)
            l12 = solve_triangular(lower, k_old, lower=True, check_finite=False)
            l22 = cholesky(k_new - l12.T @ l12)
            z = solve_triangular(l22, y - l12.T @ self._z[2 * f:], lower=True)
            v = solve_triangular(l22, h - l12.T @ v_tail, lower=True)
        else:
            l12 = np.zeros((0, 2))
            l22 = cholesky(k_new)
            z = solve_triangular(l22, y, lower=True)
            v = solve_triangular(l22, h, lower=True)
        self._first = np.append(self._first, f).astype(np.intp)
        self._rows = [*self._rows, np.hstack([l12.T, l22])]
        self._vrows = [*self._vrows, v]
        self._z = np.concatenate([self._z, z])
        self._lam = self._lam + v.T @ v
        self._eta = self._eta + v.T @ z
        self._grow_tail(f, l12, l22, v)

    def _grow_tail(self, f: int, l12, l22, v) -> None:
        """The dense trailing factor from the new row's window start on, with the new row."""
        t0, lower, vt = self._tail
        if f < t0:
            t0, lower, vt = f, *self._dense(f, self._k - 1)
        cut = 2 * (f - t0)
        lower, vt = lower[cut:, cut:], vt[cut:]
        w = lower.shape[0]
        out = np.zeros((w + 2, w + 2))
        out[:w, :w] = lower
        out[w:, :w] = l12.T
        out[w:, w:] = l22
        self._tail = (f, out, np.vstack([vt, v]))

    def _dense(self, s: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(L[s:k, s:k], V[s:k]) assembled from the kept rows."""
        w = 2 * (k - s)
        lower = np.zeros((w, w))
        for i in range(s, k):
            f, row = self._first[i], self._rows[i]
            lo = max(f, s)
            lower[2 * (i - s):2 * (i - s) + 2, 2 * (lo - s):2 * (i - s) + 2] = row[:, 2 * (lo - f):]
        v = np.vstack(self._vrows[s:k]) if k > s else np.zeros((0, self._p))
        return lower, v

    def _trailing(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """(L[s:, s:], V[s:]) of the factored rows, from the dense tail when it reaches back to s."""
        t0, lower, vt = self._tail
        if s >= t0:
            cut = 2 * (s - t0)
            return (lower if cut == 0 else np.ascontiguousarray(lower[cut:, cut:])), vt[cut:]
        return self._dense(s, self._k)

    # ----- updates -----
    def add(self, nodes, weights, value, *, kind: int = DRIFT, fixed_var_m2=(0.0, 0.0),
            features=None, design=None) -> None:
        """Append one observation: its rows of the factor and of V, and its information on beta
        (a grid that no longer covers the data is laid again and everything refactored)."""
        prepared = self._prepare(nodes, weights, value, kind, fixed_var_m2, features, design)
        regrid = bool(self._long) and (self._basis is None or not self._basis.covers(prepared[0]))
        self._store(*prepared)
        if regrid:
            self._refactor()
            return
        self._times = self._obs_times()
        self._factor_next(self.n_obs - 1)
        self._solved()

    def with_hyperparameters(self, kernel: Kernel, noise: DriftNoise, linear_var=None) -> "ScalableGP":
        """A new GP with another kernel, noise (and linear prior): its grids laid again, refactored."""
        out = self.copy()
        out.kernel, out.noise = kernel, noise
        if linear_var is not None:
            out.linear_var = np.asarray(linear_var, dtype=np.float64).reshape(self.n_linear)
        out._long, out._short = split_kernel(kernel)
        out._kept.blocks = (-1, [])
        out._basis = None
        out._refactor()
        return out

    def extended(self, noise=None, linear_var=()) -> "ScalableGP":
        """`Observations.extended`, with beta grown by the new unknowns (no stored drift loads them)."""
        out = super().extended(noise, linear_var)
        extra = np.asarray(linear_var, dtype=np.float64).reshape(-1)
        if len(extra):
            k = len(extra)
            lam = np.zeros((self._p + k, self._p + k))
            lam[:self._p, :self._p] = self._lam
            lam[self._p:, self._p:] = np.diag(1.0 / extra)
            out._lam, out._eta = lam, np.concatenate([self._eta, np.zeros(k)])
            out._vrows = [np.hstack([v, np.zeros((2, k))]) for v in self._vrows]
            t0, lower, vt = self._tail
            out._tail = (t0, lower, np.hstack([vt, np.zeros((len(vt), k))]))
            out._solved()
        return out

    def subset(self, which: slice) -> FunctionalGP:
        """An exact GP holding a contiguous range of the observations (not factorised): learning's."""
        return self._subset_into(FunctionalGP(self.kernel, self.noise, self.linear_var), which)

    # ----- inference -----
    def _start(self, times) -> int:
        """First observation the short terms correlate with any of `times` (n_obs: none)."""
        if self._short is None:
            return self.n_obs
        return self.first_correlated(times, self._short)

    def _query(self, s: int):
        """Per-state caches for queries starting at observation s: (L[s:, s:], V[s:], the window's
        observations, G^-1 (y - H beta_hat) on them)."""
        got = self._queries.get(s)
        if got is None:
            lower, v = self._trailing(s)
            resid = self._z[2 * s:] - v @ self._beta if self._p else self._z[2 * s:]
            alpha = solve_triangular(lower, resid, lower=True, trans="T", check_finite=False)
            window = self._subset_into(Observations(self.kernel, self.noise, self.linear_var), slice(s, None))
            got = self._queries[s] = (lower, v, window, alpha)
        return got

    def _cross(self, pts: np.ndarray, s: int) -> np.ndarray:
        """(2N, 2(n - s)) short cross-covariance of w at points with the observations from s on."""
        if s >= self.n_obs:
            return np.zeros((2 * len(pts), 0))
        return self._query(s)[2].cross(pts, self._short)

    def _loadings(self, pts: np.ndarray) -> np.ndarray:
        """(2N, P) h: w at the points on beta (the basis; theta loads no current)."""
        phi = self._basis.phi(pts) if self._basis is not None else np.zeros((2 * len(pts), 0))
        return np.hstack([phi, np.zeros((2 * len(pts), self.n_linear))])

    def moments(self, pts: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As `FunctionalGP.moments`: U = [w at pts; theta], its mean, Sigma A^T and A Sigma A^T."""
        m2, p, size = 2 * len(pts), self.n_linear, self._p - self.n_linear
        s = self._start(pts[:, 2])
        at = a.T
        h = np.zeros((m2 + p, self._p))
        h[:m2] = self._loadings(pts)
        h[m2:, size:] = np.eye(p)
        prior = np.zeros((m2, m2))
        if self._short is not None:
            prior += as_matrix(self._short.cov(pts, pts))
        if self._basis is not None:
            prior += self._basis.prior_gap(pts, h[:m2, :size])
        mu = h @ self._beta if self._p else np.zeros(m2 + p)
        sigma_at = np.zeros((m2 + p, 2))
        sigma_at[:m2] = prior @ at[:m2]
        qta = h.T @ at
        if s < self.n_obs:
            lower, v, _, alpha = self._query(s)
            kx = self._cross(pts, s)
            mu[:m2] += kx @ alpha
            t = solve_triangular(lower, kx.T @ at[:m2], lower=True, check_finite=False)
            sigma_at[:m2] -= kx @ solve_triangular(lower, t, lower=True, trans="T", check_finite=False)
            qta = qta - v.T @ t
        if self._p:
            m = cho_solve((self._cl, True), qta)
            sigma_at += h @ m
            if s < self.n_obs:
                sigma_at[:m2] -= kx @ solve_triangular(lower, v @ m, lower=True, trans="T", check_finite=False)
        return mu, sigma_at, a @ sigma_at

    def mean_and_cross(self, points: np.ndarray, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (2N,) of w at points (and, for the exact GP's callers, their short
        cross-covariance with the observations from the short terms' window on)."""
        pts = with_time(points)
        s = self._start(pts[:, 2])
        mean = self._loadings(pts) @ self._beta if self._p else np.zeros(2 * len(pts))
        kx = self._cross(pts, s)
        if s < self.n_obs:
            mean = mean + kx @ self._query(s)[3]
        return mean, kx

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (N, 2) in m/s and per-point 2x2 covariance (N, 2, 2) in m^2/s^2."""
        pts = with_time(points)
        if len(pts) > MAX_POINTS:
            parts = [self.predict(pts[i:i + MAX_POINTS]) for i in range(0, len(pts), MAX_POINTS)]
            return np.vstack([m for m, _ in parts]), np.concatenate([c for _, c in parts])
        n = len(pts)
        s = self._start(pts[:, 2])
        h = self._loadings(pts)
        mean = h @ self._beta if self._p else np.zeros(2 * n)
        cov = self.kernel.diag(pts)
        q = h
        if self._basis is not None:
            phi = h[:, :self._basis.size].reshape(n, 2, -1)
            cov = cov - np.einsum("iak,ibk->iab", phi, phi)
        if s < self.n_obs:
            lower, v, _, alpha = self._query(s)
            kx = self._cross(pts, s)
            mean = mean + kx @ alpha
            y = solve_triangular(lower, kx.T, lower=True, check_finite=False)
            yb = y.reshape(-1, n, 2)
            cov = cov - np.einsum("kia,kib->iab", yb, yb)
            q = q - y.T @ v
        if self._p:
            t = solve_triangular(self._cl, q.T, lower=True, check_finite=False).reshape(-1, n, 2)
            cov = cov + np.einsum("kia,kib->iab", t, t)
        return mean.reshape(-1, 2), cov

    def linear_posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean (P,) and covariance (P, P) of the linear unknowns."""
        p, size = self.n_linear, self._p - self.n_linear
        if not p:
            return np.zeros(0), np.zeros((0, 0))
        sel = np.zeros((self._p, p))
        sel[size:] = np.eye(p)
        return self._beta[size:].copy(), cho_solve((self._cl, True), sel)[size:]

    def linear_cross(self) -> np.ndarray:
        raise NotImplementedError("ScalableGP keeps the linear unknowns out of the Gram matrix: use moments")

    def stream_mean(self, points: np.ndarray) -> np.ndarray:
        """Posterior mean of the streamfunction (m^2/s) where the kernel defines one."""
        pts = with_time(points)
        self.kernel.stream_cov(pts[:1], pts[:1])   # raises for kernels without one
        out = np.zeros(len(pts))
        if self._basis is not None:
            out += self._basis.stream(pts) @ self._beta[:self._basis.size]
        s = self._start(pts[:, 2])
        if s < self.n_obs:
            window, alpha = self._query(s)[2:]
            block = self._short.stream_cov(pts, window._nodes)
            summer = window._summer(window._weights, window._starts_arr)
            per_obs = np.stack([(summer @ block[..., i].T).T for i in range(2)], axis=-1)
            out += per_obs.reshape(len(pts), -1) @ alpha
        return out
