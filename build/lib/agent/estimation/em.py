"""GP-EM for one dive (paper Sec. V, Alg. 1), and the quadrature that stores a finished dive.

A dive's dead-reckoned track is cut into M equal-duration segments; the current is constant
on a segment and evaluated at its midpoint on the current guess of the true trajectory.
With C = [dt_1 I2 ... dt_M I2] the drift is C W + noise. EM alternates:

- M-step: W = mu + Sigma C^T (C Sigma C^T + R)^-1 (drift - C mu), with mu, Sigma the GP
  posterior of W at the trajectory guess given every earlier observation;
- E-step: the trajectory implied by W, P(t) = xhat(t) + integral_0^t W,

until the trajectory moves less than `tol_m` or `max_iter` is reached. Without a drift
(`drift=None`) the same iteration forecasts the dive: W = mu(P), the prediction of the drift
before the fix is used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.estimation.gp import FunctionalGP
from agent.estimation.kernels import as_matrix
from agent.core.records import Cycle


@dataclass(frozen=True)
class Segments:
    """A dive resampled into M equal-duration segments of its dead-reckoned track."""

    dt_s: np.ndarray            # (M,)
    dr_boundary_en_m: np.ndarray  # (M+1, 2) DR at segment boundaries
    dr_mid_en_m: np.ndarray     # (M, 2) DR at segment mid-times

    @property
    def boundary_time_s(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(self.dt_s)])


def segment_cycle(cycle: Cycle, n_segments: int) -> Segments:
    """Resample a cycle's DR track (linear interpolation in time) into `n_segments` segments."""
    t = cycle.time_s
    tb = np.linspace(t[0], t[-1], n_segments + 1)
    tm = 0.5 * (tb[:-1] + tb[1:])

    def interp(times):
        return np.column_stack([np.interp(times, t, cycle.dr_en_m[:, 0]), np.interp(times, t, cycle.dr_en_m[:, 1])])

    return Segments(np.diff(tb), interp(tb), interp(tm))


def trajectory(seg: Segments, current_en_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E-step: the true track implied by segment currents W -> (boundaries (M+1,2), midpoints (M,2))."""
    step = current_en_mps * seg.dt_s[:, None]
    cum = np.vstack([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    return seg.dr_boundary_en_m + cum, seg.dr_mid_en_m + cum[:-1] + 0.5 * step


@dataclass(frozen=True)
class EmResult:
    current_en_mps: np.ndarray   # (M, 2) W
    boundary_en_m: np.ndarray    # (M+1, 2) corrected track
    mid_en_m: np.ndarray         # (M, 2) where W applies
    iterations: int
    drift_mean_en_m: np.ndarray  # C mu at the final trajectory (prior forecast of the drift)
    drift_cov_m2: np.ndarray     # C Sigma C^T (GP part, without observation noise)
    last_eval: tuple             # (W whose track was evaluated, its GP moments): warm start


def _moments(gp: FunctionalGP, mid: np.ndarray, c: np.ndarray):
    """GP posterior of W at a trajectory guess: mu (2M,), Sigma C^T (2M, 2), C Sigma C^T (2, 2)."""
    mu, kpo = gp.mean_and_cross(mid)
    kpp_ct = as_matrix(gp.kernel.cov(mid, mid)) @ c.T
    sigma_ct = kpp_ct - kpo @ gp.solve(kpo.T @ c.T) if gp.n_obs else kpp_ct
    return mu, sigma_ct, c @ sigma_ct


def em_cycle(gp: FunctionalGP, seg: Segments, drift_en_m: np.ndarray | None = None,
             noise_var_m2: float = 0.0, max_iter: int = 30, tol_m: float = 1.0,
             warm: tuple | None = None) -> EmResult:
    """Run GP-EM on one dive against the GP's current observations (the Markov assumption).

    `warm` is another run's `last_eval` on the same GP (the forecast's, for the fit): its
    moments are reused for the first M-step instead of being recomputed.
    """
    m = len(seg.dt_s)
    c = np.kron(seg.dt_s[None, :], np.eye(2))  # (2, 2M)
    w = np.zeros((m, 2))
    iterations = 0
    for iterations in range(1, max_iter + 1):
        if warm is not None and iterations == 1:
            w, moments = warm
        else:
            moments = _moments(gp, trajectory(seg, w)[1], c)
        last_eval = (w, moments)
        mu, sigma_ct, c_sigma_ct = moments
        if drift_en_m is None:
            w_flat = mu
        else:
            s = c_sigma_ct + noise_var_m2 * np.eye(2)
            w_flat = mu + sigma_ct @ np.linalg.solve(s, np.asarray(drift_en_m) - c @ mu)
        w_new = w_flat.reshape(m, 2)
        moved = float(np.max(np.hypot(*(trajectory(seg, w_new)[0] - trajectory(seg, w)[0]).T)))
        w = w_new
        if moved < tol_m:
            break
    boundary, mid = trajectory(seg, w)
    return EmResult(w, boundary, mid, iterations, c @ mu, 0.5 * (c_sigma_ct + c_sigma_ct.T), last_eval)


def quadrature_nodes(seg: Segments, boundary_en_m: np.ndarray, n_nodes: int | None,
                     mid_en_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights (s) representing the dive's integral of w along its corrected track.

    `n_nodes=None` keeps the EM's own midpoint rule (exact to what EM used); otherwise
    Gauss-Legendre nodes on the piecewise-linear track, far cheaper to correlate with later
    dives and accurate to ~1e-6 relative while the track is shorter than a few length scales.
    """
    if n_nodes is None or n_nodes >= len(seg.dt_s):
        return mid_en_m, seg.dt_s.copy()
    x, wq = np.polynomial.legendre.leggauss(n_nodes)
    tb = seg.boundary_time_s
    duration = tb[-1]
    tq = 0.5 * duration * (x + 1.0)
    nodes = np.column_stack([np.interp(tq, tb, boundary_en_m[:, 0]), np.interp(tq, tb, boundary_en_m[:, 1])])
    return nodes, 0.5 * duration * wq
