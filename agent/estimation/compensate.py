"""Waypoint compensation: where to send a dead-reckoning vehicle so the current carries it to g.

Theory of operation (method.md, "Waypoint compensation"; physics of sim/vehicle.py):

- Steering at an aim `a` from the dive's start fix `p0`, DR moves straight at the through-water
  velocity `v = U (a − p0)/|a − p0|` and the vehicle surfaces when DR is within the accept
  radius r of `a`: after `T = max(|a − p0| − r, 0)/U`, at DR position `p0 + v T`.
- The true position is `x(t) = p0 + v t + δ(t)`, `δ(t) = ∫₀ᵗ w(x(s)) ds`, so the vehicle
  surfaces at `F(a) = p0 + v T + D(a)` with the drift `D(a) = δ(T)`.
- We solve `F(a) = g`. The plain fixed point `a ← g − D(a) + r u(a)` (method.md's
  `a ← g − D(a)`, plus the accept-radius standoff) converges like (|w|/U)^k; we precondition
  it with the Jacobian F would have in a uniform current equal to the path-mean drift
  velocity `w̄ = D/T`, `J = u uᵀ + (1 − r/d)(I − u uᵀ) + w̄ uᵀ/U` (one step is exact for a
  uniform current), and halve the step whenever the residual grows (damping).
- The path is integrated by Picard sweeps interleaved with the aim updates: each iteration
  `predict`s the field once on the whole candidate path (nodes every ≤ dt_s), then
  re-integrates δ by the trapezoidal rule. At convergence the path is a fixed point of the
  implicit trapezoidal rule (second order; with dt_s = 60 s its error is far below a metre
  for ocean-scale fields). Converged = residual |F(a) − g| < tol_m and the path moved < tol_m.
- No solution (a current at least as fast as the vehicle, against it): the iteration cannot
  converge; we return the aim with the smallest residual and `converged=False`. Steps are
  trust-limited (at most doubling the leg) and the node count capped, so nothing blows up.

Arrival uncertainty (`cov_mode`):
- "correlated": each axis' drift std is bounded by ∫ std(w_axis) dt (std of a sum ≤ the sum of
  stds, equality when the currents along the path are fully correlated): conservative. The
  east/north correlation is that of the path-integrated covariance ∫ cov(w) dt.
- "joint": the exact posterior covariance of the linear functional ∫ w dt along the (fixed)
  predicted path, `C K** Cᵀ − (C K*o) G⁻¹ (C K*o)ᵀ`, when the field carries a functional GP
  (`field.gp_` with `kernel`, `mean_and_cross`, `solve`, `n_obs`: CurrentEstimator does).
- "auto" (default): joint if available, else correlated.
Both ignore that an error in w also moves the path (second order). `start_std_m` adds the
start fix's per-axis GPS error (the vehicle dead-reckons from the fix, not from the truth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_PATH_NODES = 4000  # cap on path nodes per leg; dt grows beyond it (only for absurd legs)
MAX_JOINT_NODES = 400  # nodes for the joint covariance (resampled along the path)
_COV_MODES = ("auto", "correlated", "joint")


@dataclass(frozen=True)
class AimPoint:
    """One compensated leg: where to steer, and what we expect to happen."""

    aim_en_m: np.ndarray  # where to send the vehicle
    target_en_m: np.ndarray  # the intended target
    predicted_arrival_en_m: np.ndarray  # predicted true surfacing position
    predicted_drift_en_m: np.ndarray  # ∫ w dt along the predicted true path
    arrival_std_m: np.ndarray  # (2,) per-axis std of the arrival
    duration_s: float  # predicted dive duration T
    iterations: int
    converged: bool
    arrival_cov_m2: np.ndarray | None = None  # (2, 2), diagonal = arrival_std_m**2
    cov_mode: str = "correlated"  # how the uncertainty was computed ("correlated" | "joint")
    start_en_m: np.ndarray | None = None  # where DR starts (the leg's start fix)
    limit: str = ""  # why the aim is not the compensated one (capped, current too strong); "" if it is

    @property
    def predicted_miss_m(self) -> float:
        return float(np.hypot(*(self.predicted_arrival_en_m - self.target_en_m)))


# ----- validation -----
def _point(value, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64).reshape(-1)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be two finite numbers (east, north), got {value!r}")
    return p


def _positive(value, name: str, allow_zero: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ValueError(f"{name} must be finite and {'>=' if allow_zero else '>'} 0, got {value!r}")
    return x


def _predict(field, points: np.ndarray, times=None) -> tuple[np.ndarray, np.ndarray]:
    mean, cov = field.predict(points) if times is None else field.predict(points, time_s=times)
    mean = np.asarray(mean, dtype=np.float64).reshape(len(points), 2)
    cov = np.asarray(cov, dtype=np.float64).reshape(len(points), 2, 2)
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise ValueError(f"field.predict returned non-finite currents or covariances ({type(field).__name__})")
    return mean, cov


# ----- path integration -----
def _trapz_weights(t: np.ndarray) -> np.ndarray:
    h = np.diff(t)
    w = np.zeros_like(t)
    w[:-1] += 0.5 * h
    w[1:] += 0.5 * h
    return w


def _cumtrapz(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cumulative trapezoid of (N, ...) samples, starting at 0."""
    h = np.diff(t).reshape((-1,) + (1,) * (y.ndim - 1))
    return np.concatenate([np.zeros((1,) + y.shape[1:]), np.cumsum(0.5 * h * (y[1:] + y[:-1]), axis=0)])


def _resample(t_old: np.ndarray, y_old: np.ndarray, t_new: np.ndarray) -> np.ndarray:
    """Piecewise-linear (N, 2) samples at new times, extrapolated with the last slope."""
    out = np.column_stack([np.interp(t_new, t_old, y_old[:, 0]), np.interp(t_new, t_old, y_old[:, 1])])
    if len(t_old) >= 2:
        late = t_new > t_old[-1]
        if np.any(late):
            slope = (y_old[-1] - y_old[-2]) / (t_old[-1] - t_old[-2])
            out[late] = y_old[-1] + (t_new[late, None] - t_old[-1]) * slope
    return out


@dataclass
class _Path:
    time_s: np.ndarray  # (n+1,)
    points_en_m: np.ndarray  # where the field was evaluated (the guess)
    drift_en_m: np.ndarray  # δ(t) re-integrated from the field at the guess
    mean_en_mps: np.ndarray
    cov_mps2: np.ndarray
    moved_m: float  # max |δ_new − δ_guess|: Picard inconsistency


def _sweep(field, p0, v, duration, guess: _Path | None, dt_s: float, t0_s: float | None = None) -> _Path:
    n = max(1, min(math.ceil(duration / dt_s - 1e-9), MAX_PATH_NODES))
    t = np.linspace(0.0, duration, n + 1)
    delta_guess = np.zeros((n + 1, 2)) if guess is None else _resample(guess.time_s, guess.drift_en_m, t)
    points = p0 + t[:, None] * v + delta_guess
    mean, cov = _predict(field, points, None if t0_s is None else t0_s + t)
    delta = _cumtrapz(t, mean)
    moved = float(np.max(np.hypot(*(delta - delta_guess).T)))
    return _Path(t, points, delta, mean, cov, moved)


# ----- uncertainty -----
def _gp_of(field):
    gp = getattr(field, "gp_", None)
    if gp is not None and all(hasattr(gp, a) for a in ("kernel", "mean_and_cross", "solve", "n_obs")):
        return gp
    return None


def _correlated_cov(path: _Path) -> np.ndarray:
    t, cov = path.time_s, path.cov_mps2
    wq = _trapz_weights(t)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))  # (N, 2)
    s = wq @ std
    icov = np.einsum("i,iab->ab", wq, cov)
    denom = math.sqrt(max(icov[0, 0] * icov[1, 1], 0.0))
    rho = float(np.clip(icov[0, 1] / denom, -1.0, 1.0)) if denom > 0 else 0.0
    return np.array([[s[0] ** 2, rho * s[0] * s[1]], [rho * s[0] * s[1], s[1] ** 2]])


def _joint_cov(gp, path: _Path, t0_s: float | None = None) -> np.ndarray:
    """Posterior covariance of ∫ w dt (trapezoid on ≤ MAX_JOINT_NODES path nodes) under a functional GP;
    with `t0_s` the nodes carry their times (a space-time prior)."""
    t, pts = path.time_s, path.points_en_m
    if len(t) > MAX_JOINT_NODES:
        tq = np.linspace(t[0], t[-1], MAX_JOINT_NODES)
        pts = _resample(t, pts, tq)
        t = tq
    wq = _trapz_weights(t)
    if t0_s is not None:
        pts = np.column_stack([pts, t0_s + t])
    prior = np.einsum("i,j,ijab->ab", wq, wq, gp.kernel.cov(pts, pts))
    if gp.n_obs:
        _, kxo = gp.mean_and_cross(pts)  # (2N, 2n), point-major rows
        ck = np.einsum("i,iak->ak", wq, kxo.reshape(len(pts), 2, -1))  # (2, 2n)
        prior = prior - ck @ gp.solve(ck.T)
    cov = 0.5 * (prior + prior.T)
    evals, evecs = np.linalg.eigh(cov)
    return (evecs * np.clip(evals, 0.0, None)) @ evecs.T


# ----- the solver -----
def _jacobian(u: np.ndarray, d: float, r: float, w_bar: np.ndarray, speed: float) -> np.ndarray:
    uu = np.outer(u, u)
    return uu + (1.0 - r / d) * (np.eye(2) - uu) + np.outer(w_bar, u) / speed


def compensate(field, start_en_m, target_en_m, speed_mps, accept_radius_m=100.0, dt_s=60.0,
               max_iter=30, tol_m=1.0, *, start_std_m=0.0, cov_mode="auto", start_time_s=None) -> AimPoint:
    """Aim point such that the predicted true surfacing position is `target_en_m`.

    `field` is anything with `predict(points (N, 2)) -> (mean (N, 2) m/s, cov (N, 2, 2))`; with
    `start_time_s` (the dive's start, for a field that changes in time) it is asked
    `predict(points, time_s=times)` at the times the vehicle is predicted to be there.
    """
    p0 = _point(start_en_m, "start_en_m")
    g = _point(target_en_m, "target_en_m")
    speed = _positive(speed_mps, "speed_mps")
    r = _positive(accept_radius_m, "accept_radius_m", allow_zero=True)
    dt_s = _positive(dt_s, "dt_s")
    tol_m = _positive(tol_m, "tol_m")
    start_std = _positive(start_std_m, "start_std_m", allow_zero=True)
    if int(max_iter) < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter!r}")
    if cov_mode not in _COV_MODES:
        raise ValueError(f"cov_mode must be one of {_COV_MODES}, got {cov_mode!r}")
    gp = _gp_of(field)
    if cov_mode == "joint" and gp is None:
        raise ValueError(f"cov_mode='joint' needs a field with a functional GP (gp_), got {type(field).__name__}")
    mode = "joint" if (cov_mode == "joint" or (cov_mode == "auto" and gp is not None)) else "correlated"

    if np.hypot(*(g - p0)) <= r:  # already there: the vehicle would surface at once
        cov = start_std**2 * np.eye(2)
        return AimPoint(g.copy(), g.copy(), p0.copy(), np.zeros(2), np.full(2, start_std), 0.0, 0, True,
                        cov, mode, p0.copy())

    a = g.copy()
    guess: _Path | None = None
    best = None  # (merit, a, path, duration, step)
    lam = 1.0
    converged = False
    iterations = 0
    reach = float(np.hypot(*(g - p0)))
    for iterations in range(1, int(max_iter) + 1):
        off = a - p0
        d = float(np.hypot(*off))
        duration = max(d - r, 0.0) / speed
        path = None
        if duration > 0.0:
            u = off / d
            path = _sweep(field, p0, speed * u, duration, guess, dt_s, start_time_s)
            drift = path.drift_en_m[-1]
            resid = g - (p0 + speed * duration * u + drift)
            moved = path.moved_m
        else:
            u, drift, resid, moved = None, np.zeros(2), g - p0, 0.0
        rn = float(np.hypot(*resid))
        merit = rn + moved  # the residual only counts once the path is self-consistent
        if rn < tol_m and moved < tol_m:
            best = (merit, a.copy(), path, duration, None)
            converged = True
            break
        if best is None or merit <= best[0]:
            step = resid
            if u is not None:
                try:
                    newton = np.linalg.solve(_jacobian(u, d, r, drift / duration, speed), resid)
                    if np.all(np.isfinite(newton)):
                        step = newton
                except np.linalg.LinAlgError:
                    pass
            limit = max(d, reach)  # trust region: at most double the leg per step
            norm = float(np.hypot(*step))
            if norm > limit:
                step = step * (limit / norm)
            best = (merit, a.copy(), path, duration, step)
            lam = min(1.0, 2.0 * lam)
            guess = path if path is not None else guess
            a = a + lam * step
        else:  # worse than the best point: damp, retrying along its step from its path
            lam *= 0.5
            guess = best[2] if best[2] is not None else guess
            a = best[1] + lam * best[4]

    rn, a, path, duration, _ = best
    off = a - p0
    d = float(np.hypot(*off))
    if duration > 0.0 and path is not None and abs(path.time_s[-1] - duration) < 1e-9 * max(duration, 1.0):
        drift = path.drift_en_m[-1].copy()
        arrival = p0 + speed * duration * off / d + drift
        cov = _joint_cov(gp, path, start_time_s) if mode == "joint" else _correlated_cov(path)
    else:
        drift, arrival, cov = np.zeros(2), p0.copy(), np.zeros((2, 2))
    cov = cov + start_std**2 * np.eye(2)
    return AimPoint(a, g.copy(), arrival, drift, np.sqrt(np.diag(cov)), float(duration), iterations,
                    converged, cov, mode, p0.copy())


@dataclass(frozen=True)
class _UniformField:
    """A uniform current with a constant per-axis variance (the DAC model)."""

    current_en_mps: np.ndarray
    var_mps2: float = 0.0

    def predict(self, points_en_m):
        n = len(np.asarray(points_en_m).reshape(-1, 2))
        return np.tile(self.current_en_mps, (n, 1)), np.tile(self.var_mps2 * np.eye(2), (n, 1, 1))


def dac_aim(current_en_mps, start_en_m, target_en_m, speed_mps, accept_radius_m=100.0, *,
            current_std_mps=0.0, start_std_m=0.0, **kwargs) -> AimPoint:
    """DAC baseline: compensate for one uniform current (drift = current × T, T self-consistent).

    Same geometry as `compensate` (accept-radius standoff included), so the comparison isolates
    the current model. For a uniform current the preconditioned iteration is exact in one step.
    """
    w = _point(current_en_mps, "current_en_mps")
    std = _positive(current_std_mps, "current_std_mps", allow_zero=True)
    kwargs.setdefault("cov_mode", "correlated")
    return compensate(_UniformField(w, std**2), start_en_m, target_en_m, speed_mps, accept_radius_m,
                      start_std_m=start_std_m, **kwargs)


# A compensated aim moves at most this many leg lengths from its target. In a uniform cross
# current c the aim moves L c / sqrt(U^2 - c^2): one leg at c = 0.71 U, two legs at c = 0.89 U,
# so 2 still lets the vehicle fight any current it can make headway against, while a wrong or
# wildly uncertain estimate cannot send it kilometres off a short leg.
MAX_SHIFT_LEGS = 2.0
FLY_SWEEPS = 20


def fly(field, start_en_m, aim_en_m, speed_mps, accept_radius_m=100.0, dt_s=60.0, tol_m=1.0, start_time_s=None):
    """(arrival, drift, duration) of a leg steered at a fixed aim: Picard sweeps to a self-consistent path."""
    p0, a = _point(start_en_m, "start_en_m"), _point(aim_en_m, "aim_en_m")
    d = float(np.hypot(*(a - p0)))
    duration = max(d - accept_radius_m, 0.0) / speed_mps
    if duration <= 0.0:
        return p0.copy(), np.zeros(2), 0.0
    v = speed_mps * (a - p0) / d
    path = None
    for _ in range(FLY_SWEEPS):
        path = _sweep(field, p0, v, duration, path, dt_s, start_time_s)
        if path.moved_m < tol_m:
            break
    drift = path.drift_en_m[-1].copy()
    return p0 + v * duration + drift, drift, duration


def _limited(field, leg: AimPoint, aim, speed_mps, accept_radius_m, reason: str, start_time_s=None) -> AimPoint:
    arrival, drift, duration = fly(field, leg.start_en_m, aim, speed_mps, accept_radius_m, start_time_s=start_time_s)
    return AimPoint(np.asarray(aim, float), leg.target_en_m, arrival, drift, leg.arrival_std_m, duration,
                    leg.iterations, leg.converged, leg.arrival_cov_m2, leg.cov_mode, leg.start_en_m, reason)


def compensate_plan(field, start_en_m, targets_en_m, speed_mps, accept_radius_m=100.0, *,
                    max_shift_legs: float | None = MAX_SHIFT_LEGS, start_time_s=None, **kwargs) -> list[AimPoint]:
    """Compensate a sequence of legs, each starting from the previous leg's predicted arrival.

    A leg no aim can make (the current too strong for the vehicle) keeps its intended waypoint;
    an aim more than `max_shift_legs` leg lengths from its target is pulled back to that
    distance (None: no cap). Either way the AimPoint's `limit` says why. With `start_time_s`
    each leg is predicted at its own times (legs chained in time as in space)."""
    targets = np.asarray(targets_en_m, dtype=np.float64)
    if targets.ndim != 2 or targets.shape[1] != 2 or not np.all(np.isfinite(targets)):
        raise ValueError(f"targets_en_m must be a finite (K, 2) array, got shape {targets.shape}")
    if max_shift_legs is not None and not max_shift_legs > 0:
        raise ValueError(f"max_shift_legs must be > 0 or None, got {max_shift_legs!r}")
    start = _point(start_en_m, "start_en_m")
    t0 = None if start_time_s is None else float(start_time_s)
    legs: list[AimPoint] = []
    for target in targets:
        leg = compensate(field, start, target, speed_mps, accept_radius_m, start_time_s=t0, **kwargs)
        length = float(np.hypot(*(target - start)))
        shift = float(np.hypot(*(leg.aim_en_m - target)))
        if not leg.converged:
            leg = _limited(field, leg, target, speed_mps, accept_radius_m,
                           f"current too strong for {speed_mps:.2f} m/s: no aim reaches the target (the best "
                           f"misses by {leg.predicted_miss_m:.0f} m); intended waypoint kept", t0)
        elif max_shift_legs is not None and shift > max_shift_legs * max(length, accept_radius_m):
            cap = max_shift_legs * max(length, accept_radius_m)
            aim = target + (leg.aim_en_m - target) * (cap / shift)
            leg = _limited(field, leg, aim, speed_mps, accept_radius_m,
                           f"aim {shift:.0f} m from the target, capped at {cap:.0f} m ({max_shift_legs:g}x the "
                           f"{length:.0f} m leg)", t0)
        legs.append(leg)
        start = leg.predicted_arrival_en_m
        t0 = None if t0 is None else t0 + leg.duration_s
    return legs
