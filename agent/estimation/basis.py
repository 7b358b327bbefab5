"""The basis a scalable GP holds the kernel's lasting terms in (`agent.estimation.scalable`).

`split_kernel` says which terms: those with an infinite horizon (a static field, a steady part)
and the oscillators (tidal and inertial terms). `Basis` lays each an inducing grid around the
data (the DTC, whitened) and gives the loadings of points and observations on its
coefficients; an oscillator's coefficients are rotating amplitudes whose time evolution the
scalable GP carries (docs/estimation.md, "Cost that does not grow").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from agent.estimation.kernels import Kernel, SpaceTime, SquaredExponential, Sum, as_matrix
from agent.estimation.observations import cholesky
from agent.estimation.time_factors import Oscillation

GRID_SPACING = 0.5        # inducing points every this many length scales ...
GRID_MARGIN = 1.5         # ... out to this many beyond the data
MAX_GRID_POINTS = 400     # per term (2 unknowns each); beyond, the spacing widens
SMOOTH_OVER = 3.0         # a term whose length scale is this many times the data box's extent ...
SMOOTH_GRID = 2           # ... has this many points a side, spanning the box
GRID_JITTER = 1e-8        # relative, on K(Z, Z): the grid's Gram matrix is numerically singular


def _leaves(kernel: Kernel) -> list[Kernel]:
    return [t for k in kernel.terms for t in _leaves(k)] if isinstance(kernel, Sum) else [kernel]


def oscillator(term: Kernel) -> bool:
    """Whether a term is a spatial field times a quasi-periodic factor (a tidal constituent, the
    inertial oscillation): the basis holds it as a rotating oscillator."""
    return isinstance(term, SpaceTime) and isinstance(term.time, Oscillation) and \
        isinstance(term.space, SquaredExponential)


def split_kernel(kernel: Kernel) -> tuple[tuple[Kernel, ...], Kernel | None]:
    """(the terms of the kernel's sum the basis holds: those with an infinite horizon and the
    oscillators; the sum of the others or None)."""
    terms = _leaves(kernel)
    long = tuple(t for t in terms if not math.isfinite(t.horizon_s) or oscillator(t))
    short = tuple(t for t in terms if t not in long)
    return long, (None if not short else short[0] if len(short) == 1 else Sum(short))


def _length_m(term: Kernel) -> float:
    """The smallest spatial length scale inside a term (its grid's scale)."""
    found = []
    term.rewrite(lambda k: found.append(k.length_m) if isinstance(k, SquaredExponential) else None)
    if not found:
        raise ValueError(f"kernel term {type(term).__name__} has no length scale to lay an inducing grid by")
    return min(found)


def _grid(term: Kernel, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(M, 3) inducing points (time 0) for a term around the box lo..hi: every GRID_SPACING
    length scales out to GRID_MARGIN beyond it, or, for an oscillator (its length scale fixed,
    a tide's hundreds of km) longer than SMOOTH_OVER times the box, SMOOTH_GRID points a side
    spanning the box (over the box such a field is smooth: 2 x 2 points leave 3e-5 of its
    variance out for a box an eighth of the scale, 3 x 3 points 1e-8)."""
    length = _length_m(term)
    if oscillator(term) and length > SMOOTH_OVER * float(np.max(hi - lo)):
        a, b, counts = lo, hi, np.array([SMOOTH_GRID, SMOOTH_GRID])
    else:
        a, b = lo - GRID_MARGIN * length, hi + GRID_MARGIN * length
        step = GRID_SPACING * length
        counts = np.maximum(2, np.ceil((b - a) / step).astype(int) + 1)
        while counts[0] * counts[1] > MAX_GRID_POINTS:
            step *= 1.1
            counts = np.maximum(2, np.ceil((b - a) / step).astype(int) + 1)
    e, n = np.meshgrid(np.linspace(a[0], b[0], counts[0]), np.linspace(a[1], b[1], counts[1]))
    return np.column_stack([e.ravel(), n.ravel(), np.zeros(e.size)])


@dataclass(frozen=True)
class Basis:
    """The inducing grids of the terms the basis holds, and the data box they were laid for.

    A term that never forgets is w(x) = phi(x) v; an oscillator `space * Oscillation(period, tau)`
    is w(x, t) = phi(x) (a(t) cos wt + b(t) sin wt), phi its spatial field's loadings and each
    amplitude of a and b a Matern-3/2 process of unit variance in time (its state: the value and
    its rate, the rate loading no current), k(dt) = (1 + |dt| / tau) exp(-|dt| / tau): the
    Gaussian envelope's curvature at 0, so what a few days of dives say is kept as long. Its
    coefficients are [a; b; a'; b'], 8 per inducing point."""

    terms: tuple
    grids: tuple        # (M_j, 3) points (time 0: the spatial part does not depend on it)
    factors: tuple      # L_j, lower Cholesky factor of K_j(Z_j, Z_j) (with jitter)
    box: tuple          # (east0, north0, east1, north1) of the data the grids cover
    shares: tuple = ()  # (j's reference term, sqrt(var_j / var_ref)): terms whose spatial kernels
    #                     differ by their variance alone (the constituents) share one grid and factor

    @property
    def size(self) -> int:
        return sum(2 * len(z) * (4 if oscillator(t) else 1) for t, z in zip(self.terms, self.grids))

    @classmethod
    def around(cls, terms, lo: np.ndarray, hi: np.ndarray) -> "Basis":
        grids, factors, shares, seen = [], [], [], {}
        for j, term in enumerate(terms):
            space, z = _spatial(term), _grid(term, lo, hi)
            key = (type(space), space.length_m, z.tobytes()) if isinstance(space, SquaredExponential) else j
            ref = seen.setdefault(key, j)
            if ref != j:   # K_j = s^2 K_ref: its factor is s L_ref, its loadings s times the reference's
                scale = math.sqrt(space.var_mps2 / _spatial(terms[ref]).var_mps2)
                grids.append(grids[ref])
                factors.append(scale * factors[ref])
                shares.append((ref, scale))
                continue
            kzz = as_matrix(space.cov(z, z))
            kzz[np.diag_indices_from(kzz)] += GRID_JITTER * float(np.mean(np.diag(kzz)))
            grids.append(z)
            factors.append(cholesky(kzz))
            shares.append((j, 1.0))
        return cls(tuple(terms), tuple(grids), tuple(factors), (*lo, *hi), tuple(shares))

    @property
    def rates(self) -> np.ndarray:
        """(size,) 1 / tau of each oscillator amplitude's value coefficient (0 elsewhere: a term
        that never forgets, the rates themselves)."""
        out = []
        for t, z in zip(self.terms, self.grids):
            m = 2 * len(z)
            out.append(np.concatenate([np.full(2 * m, 1.0 / t.time.tau_s), np.zeros(2 * m)])
                       if oscillator(t) else np.zeros(m))
        return np.concatenate(out)

    def covers(self, nodes: np.ndarray) -> bool:
        e0, n0, e1, n1 = self.box
        return bool(np.all((nodes[:, 0] >= e0) & (nodes[:, 0] <= e1) & (nodes[:, 1] >= n0) & (nodes[:, 1] <= n1)))

    def _parts(self, points: np.ndarray, loadings):
        """Per term, `loadings(term, spatial kernel, grid, factor)` (rows per point, point-major;
        once for the terms that share a grid), an oscillator's as [L cos wt, L sin wt, 0, 0] at
        the points' times."""
        out, done = [], {}
        for t, z, f, (ref, scale) in zip(self.terms, self.grids, self.factors, self.shares):
            if ref not in done:
                r = self.terms[ref]
                done[ref] = loadings(r, _spatial(r), z, self.factors[ref])
            load = done[ref] if scale == 1.0 else scale * done[ref]
            if oscillator(t):
                wt = (2.0 * math.pi / t.time.period_s) * points[:, 2]
                rows = load.shape[0] // len(points)
                c, s = np.repeat(np.cos(wt), rows)[:, None], np.repeat(np.sin(wt), rows)[:, None]
                load = np.hstack([load * c, load * s, np.zeros((load.shape[0], 2 * load.shape[1]))])
            out.append(load)
        return np.hstack(out)

    def phi(self, points: np.ndarray) -> np.ndarray:
        """(2N, size) loadings of w at points on the coefficients: K_j(x, Z_j) L_j^-T per term."""
        return self._parts(points, lambda t, k, z, f: solve_triangular(f, as_matrix(k.cov(z, points)), lower=True).T)

    def observe(self, nodes: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """(2, size) loadings of one observation, sum_q w_q phi(node_q)."""
        return (weights[:, None, None] * self.phi(nodes).reshape(len(nodes), 2, -1)).sum(axis=0)

    def prior_gap(self, points: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """(2N, 2N) the terms' prior at X (an oscillator's: spatial times cos(w dt)) - phi phi^T:
        what the basis leaves out of the query's prior."""
        n = len(points)
        prior = np.zeros((n, 2, n, 2))
        dt = points[:, 2, None] - points[None, :, 2]
        groups: dict = {}   # per reference term: sum_j s_j^2 (1 or cos(w_j dt)) over the terms sharing it
        for t, (ref, scale) in zip(self.terms, self.shares):
            f = np.cos((2.0 * math.pi / t.time.period_s) * dt) if oscillator(t) else np.ones((n, n))
            groups[ref] = groups.get(ref, 0.0) + scale * scale * f
        for ref, f in groups.items():
            k = _spatial(self.terms[ref]).cov(points, points).transpose(0, 2, 1, 3)   # (n, 2, n, 2)
            prior += k * f[:, None, :, None]
        return prior.reshape(2 * n, 2 * n) - phi @ phi.T

    def stream(self, points: np.ndarray) -> np.ndarray:
        """(N, size) streamfunction loadings: cov(psi(x), w(Z_j)) L_j^-T per term."""
        def load(t, k, z, f):
            c = k.stream_cov(points, z).reshape(len(points), -1)   # (N, 2 M_j), point-major like as_matrix
            return solve_triangular(f, c.T, lower=True).T
        return self._parts(points, load)


def _spatial(term: Kernel) -> Kernel:
    """The spatial kernel of a term the basis holds."""
    return term.space if oscillator(term) else term
