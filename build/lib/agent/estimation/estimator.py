"""The current estimator: GP-EM per surfacing, with the past kept as integral observations.

`CurrentEstimator` follows scikit-learn's habits: the constructor stores parameters, methods do
the work, fitted state ends in an underscore. Two ways to keep the past (method.md):

- mode="integral" (default): each finished dive stays a drift observation, a time integral of
  the field along its corrected track: 2 numbers per dive, exact for the first dive, and it
  never collapses the variance along old tracks.
- mode="paper": the paper's Alg. 1, each dive's final (P, W) becomes pseudo-targets.

`DacEstimator` is the depth-averaged-current baseline (one uniform current = last drift /
last dive duration) with the same API.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize

from agent.estimation.em import Segments, em_cycle, quadrature_nodes, segment_cycle, trajectory
from agent.estimation.gp import DIRECT, DRIFT, DriftNoise, FunctionalGP
from agent.estimation.kernels import make_kernel
from agent.core.records import MAX_DRIFT_SPEED_MPS, Cycle, CycleResult


def validate_cycle(cycle: Cycle, max_drift_speed_mps: float = MAX_DRIFT_SPEED_MPS) -> None:
    """Raise ValueError naming what is wrong with a cycle the estimator cannot use."""
    t, dr = cycle.time_s, cycle.dr_en_m
    if len(t) < 2 or len(t) != len(dr):
        raise ValueError(f"cycle needs >= 2 track samples with matching times, got {len(t)} times, {len(dr)} positions")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(dr)) and np.all(np.isfinite(cycle.fix_en_m))):
        raise ValueError("cycle has NaN or infinite times or positions")
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"cycle times must increase strictly: duplicate or backward timestamp at sample {k + 1} (t={t[k + 1]})")
    if cycle.duration_s <= 0:
        raise ValueError("cycle has zero duration")
    speed = float(np.hypot(*cycle.drift_en_m)) / cycle.duration_s
    if speed > max_drift_speed_mps:
        raise ValueError(f"cycle drift implies {speed:.2f} m/s of current, above the {max_drift_speed_mps} m/s limit")
    if not (cycle.start_std_m > 0 and cycle.fix_std_m > 0):
        raise ValueError(f"cycle GPS std must be positive, got {cycle.start_std_m}, {cycle.fix_std_m}")


class CurrentEstimator:
    """Online ocean-current estimate from surfacing drifts (Lee et al. 2019 GP-EM).

    Parameters
    ----------
    kernel : "incompressible" | "standard" | "helmholtz"
    mode : "integral" | "paper"
    length_m, var_mps2 : initial kernel length scale and per-component variance
    noise_rate_mps, noise_rel : initial drift-noise scales (see `gp.DriftNoise`)
    n_segments : EM segments per dive
    max_em_iter, em_tol_m : EM stopping rule
    learn_every : re-learn hyperparameters after every k-th cycle (0 = never automatically)
    learn_window : learn on at most this many most recent observations
    store_nodes : Gauss-Legendre nodes kept per finished dive (None = keep all segments)
    pseudo_std_mps : noise of the paper mode's pseudo-targets
    """

    def __init__(self, kernel: str = "incompressible", mode: str = "integral", *, length_m: float = 35e3,
                 var_mps2: float = 0.5, noise_rate_mps: float = 1e-3, noise_rel: float = 0.03,
                 n_segments: int = 40, max_em_iter: int = 30, em_tol_m: float = 1.0, learn_every: int = 1,
                 learn_window: int = 60, store_nodes: int | None = 8, pseudo_std_mps: float = 0.01,
                 max_drift_speed_mps: float = MAX_DRIFT_SPEED_MPS):
        if mode not in ("integral", "paper"):
            raise ValueError(f"unknown mode {mode!r}: expected 'integral' or 'paper'")
        self.kernel = kernel
        self.mode = mode
        self.length_m = length_m
        self.var_mps2 = var_mps2
        self.noise_rate_mps = noise_rate_mps
        self.noise_rel = noise_rel
        self.n_segments = n_segments
        self.max_em_iter = max_em_iter
        self.em_tol_m = em_tol_m
        self.learn_every = learn_every
        self.learn_window = learn_window
        self.store_nodes = store_nodes
        self.pseudo_std_mps = pseudo_std_mps
        self.max_drift_speed_mps = max_drift_speed_mps
        self._kernel0 = make_kernel(kernel, length_m, var_mps2)
        self._noise0 = DriftNoise(noise_rate_mps, noise_rel)
        self.gp_ = FunctionalGP(self._kernel0, self._noise0)
        self.results_: list[CycleResult] = []
        self._dives: list[tuple[Segments, Cycle, float]] = []  # with the forecast std at solve time
        self._direct: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    # ----- fitted state -----
    @property
    def n_cycles_(self) -> int:
        return len(self.results_)

    @property
    def hyperparameters_(self) -> dict[str, float]:
        noise = self.gp_.noise
        return self.gp_.kernel.hyperparameters() | {"noise_rate_mps": noise.rate_mps, "noise_rel": noise.rel,
                                                     "noise_unknown": noise.unknown}

    def _drift_noise_var(self, cycle: Cycle, drift_m: float, forecast_std_m: float) -> float:
        gps_var = cycle.start_std_m**2 + cycle.fix_std_m**2
        if self.mode == "paper":
            return gps_var
        return float(self.gp_.noise.var_m2(gps_var, cycle.duration_s, drift_m, forecast_std_m))

    # ----- updates -----
    def add_cycle(self, cycle: Cycle, learn: bool | None = None) -> CycleResult:
        """Solve one dive by GP-EM, keep it, and return what was learned from it.

        `learn=None` follows `learn_every`; re-learning is not counted in `update_ms`.
        """
        validate_cycle(cycle, self.max_drift_speed_mps)
        t0 = time.perf_counter()
        seg = segment_cycle(cycle, self.n_segments)
        forecast = em_cycle(self.gp_, seg, None, max_iter=self.max_em_iter, tol_m=self.em_tol_m)
        predicted = forecast.drift_mean_en_m if self.gp_.n_obs else np.zeros(2)
        forecast_std = float(np.sqrt(0.5 * np.trace(forecast.drift_cov_m2)))
        pred_var = self._drift_noise_var(cycle, float(np.hypot(*predicted)), forecast_std)
        predicted_cov = forecast.drift_cov_m2 + pred_var * np.eye(2)
        drift = cycle.drift_en_m
        noise_var = self._drift_noise_var(cycle, float(np.hypot(*drift)), forecast_std)
        fit = em_cycle(self.gp_, seg, drift, noise_var, self.max_em_iter, self.em_tol_m,
                       warm=forecast.last_eval)
        self._keep(seg, cycle, fit, forecast_std)
        update_ms = 1e3 * (time.perf_counter() - t0)
        result = CycleResult(
            index=self.n_cycles_, segment_dt_s=seg.dt_s, segment_en_m=fit.mid_en_m,
            current_en_mps=fit.current_en_mps, trajectory_en_m=fit.boundary_en_m, drift_en_m=drift,
            predicted_drift_en_m=predicted, predicted_drift_cov_m2=predicted_cov,
            em_iterations=fit.iterations, update_ms=update_ms, hyperparameters=self.hyperparameters_)
        self.results_.append(result)
        if learn if learn is not None else (self.learn_every and self.n_cycles_ % self.learn_every == 0):
            self.learn_hyperparameters()
        return result

    def _keep(self, seg: Segments, cycle: Cycle, fit, forecast_std_m: float) -> None:
        """Store the finished dive in the GP (Markov: it stays fixed from now on)."""
        if self.mode == "paper":
            var = self.pseudo_std_mps**2
            for p, w in zip(fit.mid_en_m, fit.current_en_mps):
                self.gp_.add(p[None], [1.0], w, kind=DIRECT, fixed_var_m2=(var, var))
        else:
            self._add_dive(self.gp_, seg, cycle, fit.boundary_en_m, fit.mid_en_m, forecast_std_m)
        self._dives.append((seg, cycle, forecast_std_m))

    def _add_dive(self, gp: FunctionalGP, seg: Segments, cycle: Cycle, boundary, mid, forecast_std_m) -> None:
        nodes, weights = quadrature_nodes(seg, boundary, self.store_nodes, mid)
        gps_var = cycle.start_std_m**2 + cycle.fix_std_m**2
        gp.add(nodes, weights, cycle.drift_en_m, kind=DRIFT, fixed_var_m2=(gps_var, gps_var),
               duration_s=cycle.duration_s, forecast_std_m=forecast_std_m)

    @staticmethod
    def _add_direct(gp: FunctionalGP, points, currents, std) -> None:
        for p, w, s in zip(points, currents, std):
            gp.add(p[None], [1.0], w, kind=DIRECT, fixed_var_m2=s**2)

    def add_current_measurements(self, points_en_m, currents_en_mps, std_mps) -> None:
        """Direct current observations (ADCP, mooring, forecast) at points, per-axis std in m/s."""
        points = np.asarray(points_en_m, dtype=np.float64).reshape(-1, 2)
        currents = np.asarray(currents_en_mps, dtype=np.float64).reshape(-1, 2)
        if len(points) != len(currents):
            raise ValueError(f"{len(points)} points but {len(currents)} currents")
        std = np.asarray(std_mps, dtype=np.float64)
        std = np.broadcast_to(std[..., None] if std.ndim == 1 and std.shape[0] != 2 else std, (len(points), 2))
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(currents)) and np.all(std > 0)):
            raise ValueError("current measurements need finite points and currents and positive std")
        self._add_direct(self.gp_, points, currents, std)
        self._direct.append((points, currents, std))

    def learn_hyperparameters(self, maxiter: int = 60) -> dict[str, float]:
        """Type-II maximum likelihood of kernel and drift-noise scales on the recent observations."""
        gp = self.gp_
        if gp.n_obs == 0 or self.mode == "paper":
            return self.hyperparameters_
        window = gp.subset(slice(max(0, gp.n_obs - self.learn_window), None))
        kernel0, noise0 = gp.kernel, gp.noise
        nk = len(kernel0.theta)
        x0 = np.concatenate([kernel0.theta, noise0.theta])
        bounds = kernel0.bounds + noise0.bounds
        # weak log-normal priors centred on the configured starting values (MAP-II)
        prior_mean = np.concatenate([self._kernel0.theta, self._noise0.theta])
        prior_std = np.concatenate([kernel0.prior_log_std, noise0.prior_log_std])

        def objective(x):
            try:
                lml = window.log_marginal_likelihood(kernel0.with_theta(x[:nk]), noise0.with_theta(x[nk:]))
            except np.linalg.LinAlgError:
                return 1e300
            return -lml + 0.5 * np.sum(((x - prior_mean) / prior_std) ** 2)

        res = minimize(objective, x0, method="L-BFGS-B", bounds=bounds, options={"maxiter": maxiter})
        if np.all(np.isfinite(res.x)) and res.fun < objective(x0):
            gp.set_hyperparameters(kernel0.with_theta(res.x[:nk]), noise0.with_theta(res.x[nk:]))
        return self.hyperparameters_

    def refine(self, max_sweeps: int = 20, tol_m: float = 1.0) -> "CurrentEstimator":
        """Batch (non-Markov) EM: re-solve every dive's trajectory jointly with all drifts."""
        if self.mode != "integral" or not self._dives:
            return self
        currents = [r.current_en_mps for r in self.results_]
        for _ in range(max_sweeps):
            gp = self._rebuild(currents)
            moved = 0.0
            new_currents = []
            for (seg, _, _), w_old in zip(self._dives, currents):
                _, mid = trajectory(seg, w_old)
                w = gp.mean_and_cross(mid)[0].reshape(-1, 2)
                moved = max(moved, float(np.max(np.hypot(*(trajectory(seg, w)[0] - trajectory(seg, w_old)[0]).T))))
                new_currents.append(w)
            currents = new_currents
            if moved < tol_m:
                break
        self.gp_ = self._rebuild(currents)
        for i, ((seg, _, _), w) in enumerate(zip(self._dives, currents)):
            boundary, mid = trajectory(seg, w)
            self.results_[i] = replace(self.results_[i], current_en_mps=w, trajectory_en_m=boundary, segment_en_m=mid)
        return self

    def _rebuild(self, currents) -> FunctionalGP:
        gp = FunctionalGP(self.gp_.kernel, self.gp_.noise)
        for (seg, cycle, forecast_std), w in zip(self._dives, currents):
            self._add_dive(gp, seg, cycle, *trajectory(seg, w), forecast_std)
        for direct in self._direct:
            self._add_direct(gp, *direct)
        return gp

    # ----- queries -----
    def predict(self, points_en_m) -> tuple[np.ndarray, np.ndarray]:
        """Current mean (N, 2) m/s and per-point 2x2 covariance (N, 2, 2) at ENU points."""
        return self.gp_.predict(points_en_m)

    def streamfunction(self, points_en_m) -> np.ndarray:
        """Posterior mean streamfunction (m^2/s) for kernels that define one."""
        return self.gp_.stream_mean(points_en_m)


class DacEstimator:
    """Depth-averaged-current baseline: one uniform current = last drift / last dive duration."""

    def __init__(self, max_drift_speed_mps: float = MAX_DRIFT_SPEED_MPS):
        self.max_drift_speed_mps = max_drift_speed_mps
        self.results_: list[CycleResult] = []
        self.current_en_mps_ = np.zeros(2)
        self.var_mps2_ = 0.0

    @property
    def hyperparameters_(self) -> dict[str, float]:
        return {}

    def add_cycle(self, cycle: Cycle, learn: bool | None = None) -> CycleResult:
        validate_cycle(cycle, self.max_drift_speed_mps)
        t0 = time.perf_counter()
        duration = cycle.duration_s
        predicted = self.current_en_mps_ * duration
        self.current_en_mps_ = cycle.drift_en_m / duration
        self.var_mps2_ = (cycle.start_std_m**2 + cycle.fix_std_m**2) / duration**2
        seg = segment_cycle(cycle, 1)
        w = self.current_en_mps_[None, :]
        boundary, mid = trajectory(seg, w)
        result = CycleResult(
            index=len(self.results_), segment_dt_s=seg.dt_s, segment_en_m=mid, current_en_mps=w,
            trajectory_en_m=boundary, drift_en_m=cycle.drift_en_m, predicted_drift_en_m=predicted,
            predicted_drift_cov_m2=np.eye(2) * self.var_mps2_ * duration**2, em_iterations=0,
            update_ms=1e3 * (time.perf_counter() - t0))
        self.results_.append(result)
        return result

    def predict(self, points_en_m):
        n = len(np.asarray(points_en_m).reshape(-1, 2))
        return np.tile(self.current_en_mps_, (n, 1)), np.tile(np.eye(2) * self.var_mps2_, (n, 1, 1))
