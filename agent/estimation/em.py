"""GP-EM for one dive (Lee et al. 2019, Sec. V, Alg. 1), and the quadrature that stores a finished dive.

A dive's dead-reckoned track is cut into M equal-duration segments; the current is constant
on a segment and evaluated at its midpoint, at the midpoint's time, on the current guess of
the true trajectory. With C = [dt_1 I2 ... dt_M I2] the drift is C W + F theta + noise, where
theta are the GP's optional linear unknowns (speed-scale error a and heading bias b, with
F = [D, R90 D], D the dive's DR displacement). EM alternates:

- M-step: U = [W; theta] = mu + Sigma A^T (A Sigma A^T + R)^-1 (drift - A mu), A = [C, F],
  with mu, Sigma the GP posterior of U at the trajectory guess given every earlier observation;
- E-step: the trajectory implied by U,
  P(t) = xhat(t) + a (xhat(t) - x0) + b R90 (xhat(t) - x0) + integral_0^t W,

until the trajectory moves less than `tol_m` or `max_iter` is reached. Without a drift
(`drift=None`) the same iteration forecasts the dive: U = mu, the prediction of the drift
before the fix is used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

R90 = np.array([[0.0, -1.0], [1.0, 0.0]])  # rotation by +90 degrees (east -> north)


@dataclass(frozen=True)
class Segments:
    """A dive resampled into M equal-duration segments of its dead-reckoned track."""

    dt_s: np.ndarray              # (M,)
    dr_boundary_en_m: np.ndarray  # (M+1, 2) DR at segment boundaries
    dr_mid_en_m: np.ndarray       # (M, 2) DR at segment mid-times
    start_time_s: float = 0.0     # time of the dive's start

    @property
    def boundary_time_s(self) -> np.ndarray:
        """Times of the boundaries since the dive's start."""
        return np.concatenate([[0.0], np.cumsum(self.dt_s)])

    @property
    def mid_time_s(self) -> np.ndarray:
        """Absolute times of the segment midpoints."""
        tb = self.boundary_time_s
        return self.start_time_s + 0.5 * (tb[:-1] + tb[1:])

    @property
    def path_length_m(self) -> float:
        """Length of the dead-reckoned path through its boundaries and midpoints in time order
        (the distance travelled through the water, as the estimator samples the track)."""
        pts = np.empty((2 * len(self.dt_s) + 1, 2))
        pts[0::2], pts[1::2] = self.dr_boundary_en_m, self.dr_mid_en_m
        return float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))

    @property
    def design(self) -> np.ndarray:
        """(2, 2) F: how a speed-scale error and a heading bias move the dive's end."""
        d = self.dr_boundary_en_m[-1] - self.dr_boundary_en_m[0]
        return np.column_stack([d, R90 @ d])


def segment_track(time_s, dr_en_m, n_segments: int) -> Segments:
    """Resample a DR track (linear interpolation in time) into `n_segments` segments."""
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    dr = np.asarray(dr_en_m, dtype=np.float64).reshape(-1, 2)
    tb = np.linspace(t[0], t[-1], n_segments + 1)
    tm = 0.5 * (tb[:-1] + tb[1:])

    def interp(times):
        return np.column_stack([np.interp(times, t, dr[:, 0]), np.interp(times, t, dr[:, 1])])

    return Segments(np.diff(tb), interp(tb), interp(tm), float(t[0]))


def segment_cycle(cycle, n_segments: int) -> Segments:
    """A cycle's DR track as `n_segments` segments."""
    return segment_track(cycle.time_s, cycle.dr_en_m, n_segments)


def trajectory(seg: Segments, current_en_mps: np.ndarray, linear=None) -> tuple[np.ndarray, np.ndarray]:
    """E-step: the true track implied by segment currents W (and the linear unknowns, if any)
    -> (boundaries (M+1, 2), midpoints (M, 2))."""
    step = current_en_mps * seg.dt_s[:, None]
    cum = np.vstack([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    boundary, mid = seg.dr_boundary_en_m, seg.dr_mid_en_m
    if linear is not None and len(linear):
        a, b = float(linear[0]), float(linear[1])
        scale = a * np.eye(2) + b * R90
        x0 = seg.dr_boundary_en_m[0]
        boundary = boundary + (boundary - x0) @ scale.T
        mid = mid + (mid - x0) @ scale.T
    return boundary + cum, mid + cum[:-1] + 0.5 * step


@dataclass(frozen=True)
class EmResult:
    current_en_mps: np.ndarray   # (M, 2) W
    boundary_en_m: np.ndarray    # (M+1, 2) corrected track
    mid_en_m: np.ndarray         # (M, 2) where W applies
    iterations: int
    drift_mean_en_m: np.ndarray  # A mu at the final trajectory (prior forecast of the drift)
    drift_cov_m2: np.ndarray     # A Sigma A^T (GP part, without observation noise)
    linear: np.ndarray           # (P,) estimate of the linear unknowns from this dive's solve
    last_eval: tuple             # (U whose track was evaluated, its GP moments): warm start


def em_cycle(gp, seg: Segments, drift_en_m: np.ndarray | None = None,
             noise_var_m2: float = 0.0, max_iter: int = 30, tol_m: float = 1.0,
             warm: tuple | None = None, design: np.ndarray | None = None, pair: int | None = 0) -> EmResult:
    """Run GP-EM on one dive against the GP's current observations (the Markov assumption); `gp`
    is exact (`gp.FunctionalGP`) or scalable (`scalable.ScalableGP`): its `moments` give the M-step.

    `warm` is another run's `last_eval` on the same GP (the forecast's, for the fit): its
    moments are reused for the first M-step instead of being recomputed. With several
    vehicles' linear unknowns, `design` is the dive's (2, P) F (its vehicle's pair of columns
    filled, default: `seg.design`) and `pair` the first of those columns (None: the dive's
    vehicle has none), whose speed-scale error and heading bias move its track.
    """
    m, p = len(seg.dt_s), gp.n_linear
    f = (seg.design if design is None else design) if p else np.zeros((2, 0))
    a = np.hstack([np.kron(seg.dt_s[None, :], np.eye(2)), f])
    u = np.zeros(2 * m + p)
    own = slice(2 * m, 2 * m) if pair is None or not p else slice(2 * m + pair, 2 * m + pair + 2)

    def track(x):
        return trajectory(seg, x[:2 * m].reshape(m, 2), x[own])

    iterations = 0
    for iterations in range(1, max_iter + 1):
        if warm is not None and iterations == 1:
            u, moments = warm
        else:
            moments = gp.moments(np.column_stack([track(u)[1], seg.mid_time_s]), a)
        last_eval = (u, moments)
        mu, sigma_at, a_sigma_at = moments
        if drift_en_m is None:
            u_new = mu
        else:
            s = a_sigma_at + noise_var_m2 * np.eye(2)
            u_new = mu + sigma_at @ np.linalg.solve(s, np.asarray(drift_en_m) - a @ mu)
        moved = float(np.max(np.hypot(*(track(u_new)[0] - track(u)[0]).T)))
        u = u_new
        if moved < tol_m:
            break
    w, lin = u[:2 * m].reshape(m, 2), u[2 * m:]
    boundary, mid = track(u)
    return EmResult(w, boundary, mid, iterations, a @ mu, 0.5 * (a_sigma_at + a_sigma_at.T), lin, last_eval)


def quadrature_nodes(seg: Segments, boundary_en_m: np.ndarray, n_nodes: int | None,
                     mid_en_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (K, 3: east, north, time) and weights (s) representing the dive's integral of w
    along its corrected track.

    `n_nodes=None` keeps the EM's own midpoint rule (exact to what EM used); otherwise
    Gauss-Legendre nodes on the piecewise-linear track, far cheaper to correlate with later
    dives and accurate to ~1e-6 relative while the track is shorter than a few length scales
    (and the dive shorter than a few coherence times).
    """
    if n_nodes is None or n_nodes >= len(seg.dt_s):
        return np.column_stack([mid_en_m, seg.mid_time_s]), seg.dt_s.copy()
    x, wq = np.polynomial.legendre.leggauss(n_nodes)
    tb = seg.boundary_time_s
    duration = tb[-1]
    tq = 0.5 * duration * (x + 1.0)
    nodes = np.column_stack([np.interp(tq, tb, boundary_en_m[:, 0]), np.interp(tq, tb, boundary_en_m[:, 1]),
                             seg.start_time_s + tq])
    return nodes, 0.5 * duration * wq
