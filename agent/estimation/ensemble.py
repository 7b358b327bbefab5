"""A forecast that cannot lose: candidate priors weighted by how well each forecast unseen dives.

One rich prior whose hyperparameters are learned from 5-30 noisy dives overfits (it can forecast
an oscillation the data cannot support). `Ensemble` runs several `CurrentEstimator`s side by
side -- a persistence-like member (an Ornstein-Uhlenbeck time factor: its forecast is an
exponentially weighted mean of past dive currents nearby), the static incompressible field, the
space-time field, and the tidal/inertial terms on the space-time field and on a long-scale
persistence -- and scores
each by its predictive density of every dive's drift computed *before* that dive's fix (the
prequential principle, Dawid 1984).

- Calibration: each member's forecast covariance is known only up to a scale c. With an
  inverse-gamma prior on c and the member's own standardised errors so far, its predictive
  density is a Student-t whose scale grows if the member has been overconfident (and shrinks
  if it has been too cautious); its reported covariance is that t's.
- Weights: dynamic model averaging (Raftery, Karny & Ettler 2010): Bayes' rule on those
  densities after each dive, with the previous weights flattened by a forgetting factor
  (w^alpha): a member that has started to forecast well takes over within a few dives, which
  plain model averaging (alpha = 1) would not let it do after a poor start. Or stacking of
  predictive distributions (Yao, Vehtari, Simpson & Gelman 2018).
- Forecast weights: a density rewards the spread a member claims as much as where it centres.
  The mean of a drift forecast is weighted instead by each member's mean scored under the
  ensemble's own forecast covariance (the same Student-t for every member: only the means
  differ), with the same averaging rule.
- The field is the mixture of the members' Gaussians: the weighted mean, and a covariance that
  carries the members' disagreement; a drift forecast is that mixture re-centred on the forecast
  weights' mean.

The maths is in docs/estimation.md ("Combining candidate priors"). The same habits as
`CurrentEstimator`: the constructor stores, fitted state appears on first use, `copy()` is
independent, and each update computes first and commits last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import gammaln

from agent.core.estimator_config import (
    CALIBRATION_DOF, FORGETTING, MEMBERS, PRIOR_DIVES, PRIOR_OPTIONS, EnsembleConfig, EstimatorConfig,
)
from agent.core.records import Cycle, CycleResult
from agent.estimation.estimator import CurrentEstimator

# The candidate priors (`MEMBERS`, each a PriorConfig) and the ensemble's defaults are part of
# the configuration: agent.core.estimator_config.
_STACK_ITER = 200
_STACK_TOL = 1e-10


def mahalanobis2(x, mean, cov) -> tuple[float, float]:
    """(squared Mahalanobis distance of x from mean, log det cov) of 2-vectors, via Cholesky."""
    chol = np.linalg.cholesky(np.asarray(cov, dtype=np.float64))
    a = np.linalg.solve(chol, np.asarray(x, dtype=np.float64) - mean)
    return float(a @ a), float(2.0 * np.sum(np.log(np.diag(chol))))


def student_log_density(z2: float, log_det: float, dof: float) -> float:
    """log density of a bivariate Student-t with `dof` degrees of freedom at squared scaled
    distance z2 from its centre, its scale matrix of log determinant `log_det`."""
    return float(gammaln(0.5 * (dof + 2.0)) - gammaln(0.5 * dof) - math.log(dof * math.pi) - 0.5 * log_det
                 - 0.5 * (dof + 2.0) * math.log1p(z2 / dof))


def calibration(z2_history: np.ndarray, dof0: float = CALIBRATION_DOF) -> tuple[np.ndarray, float]:
    """(scale per member, dof) of the members' forecast covariances after the dives scored so far.

    A member's covariance S is right up to a factor c ~ InvGamma(dof0/2, dof0/2); each scored
    dive adds its squared standardised error z^2 (chi-square with 2 dof if S were right), so
    c | errors ~ InvGamma((dof0 + 2n)/2, (dof0 + sum z^2)/2), and the next error is Student-t
    with dof0 + 2n degrees of freedom and scale matrix S (dof0 + sum z^2) / (dof0 + 2n)."""
    z2 = np.asarray(z2_history, dtype=np.float64)
    n = len(z2)
    dof = dof0 + 2.0 * n
    return (dof0 + z2.sum(axis=0)) / dof, dof


def dma_weights(log_densities: np.ndarray, prior: np.ndarray, forgetting: float = FORGETTING) -> np.ndarray:
    """Dynamic model averaging: w_k ~ w_{k-1}^alpha p_k, from the prior, dive by dive (alpha = 1
    is Bayesian model averaging: prior times the product of the predictive densities)."""
    prior = np.asarray(prior, dtype=np.float64)
    log_w = np.log(prior)
    for lp in np.asarray(log_densities, dtype=np.float64).reshape(-1, len(prior)):
        log_w = forgetting * (log_w - log_w.max()) + lp
    w = np.exp(log_w - log_w.max())
    return w / w.sum()


def stacking_weights(log_densities: np.ndarray, prior: np.ndarray, prior_dives: float = PRIOR_DIVES) -> np.ndarray:
    """Weights on the simplex maximising sum_k log sum_i w_i p_ik + prior_dives sum_i prior_i log w_i.

    `log_densities` is (n dives, K members), log p_ik. The objective is concave; the EM
    iteration w_i <- (sum_k r_ik + prior_dives prior_i) / (n + prior_dives), r_ik the share of
    member i in the mixture's density of dive k, climbs it monotonically. No dives: the prior."""
    prior = np.asarray(prior, dtype=np.float64)
    lp = np.asarray(log_densities, dtype=np.float64).reshape(-1, len(prior))
    w = prior.copy()
    if len(lp) == 0:
        return w
    lp = lp - lp.max(axis=1, keepdims=True)
    dens = np.exp(lp)
    for _ in range(_STACK_ITER):
        r = dens * w
        r /= r.sum(axis=1, keepdims=True)
        new = (r.sum(axis=0) + prior_dives * prior) / (len(lp) + prior_dives)
        if np.max(np.abs(new - w)) < _STACK_TOL:
            return new
        w = new
    return w


def mixture(weights, means, covs, mean_weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of a Gaussian mixture: means (K, ..., 2), covs (K, ..., 2, 2).

    With `mean_weights` the mean is sum_i mean_weights_i means_i instead, and the covariance the
    mixture's second moment about it (its covariance plus the outer square of the shift)."""
    w = np.asarray(weights, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64)
    covs = np.asarray(covs, dtype=np.float64)
    mean = np.tensordot(w if mean_weights is None else np.asarray(mean_weights, dtype=np.float64), means, axes=1)
    dev = means - mean
    cov = np.tensordot(w, covs + dev[..., :, None] * dev[..., None, :], axes=1)
    return mean, cov


@dataclass(frozen=True)
class _Fitted:
    members: tuple             # CurrentEstimator per member, in `Ensemble.members` order
    log_densities: np.ndarray  # (scored dives, K): each member's calibrated log predictive density
    z2: np.ndarray             # (scored dives, K): each member's squared standardised forecast error
    mean_log_densities: np.ndarray   # (scored dives, K): each member's mean under the ensemble's forecast's t
    results: tuple = ()


class Ensemble:
    """Forecast and field from a weighted combination of candidate priors (module docstring).

    `config` (an `EstimatorConfig` without a prior) with its `ensemble` (an `EnsembleConfig`:
    members, combine rule, prior weights, forgetting, calibration and stacking strengths; default
    `EnsembleConfig()`) and the options shared by every member (kernel, n_segments, learn_every,
    latitude_deg, learn_speed_scale, noise scales, ...); keyword `options` are its fields by name,
    over `config` (`Ensemble(members=("persistence", "static"), learn_every=0)`). A prior option is
    refused: each member sets its own.
    """

    def __init__(self, config: EstimatorConfig | None = None, **options):
        config = EstimatorConfig.from_options(options, config)
        if config.prior is not None:
            shaping = sorted(set(config.to_dict()) & set(PRIOR_OPTIONS))
            raise ValueError(f"{shaping[0]!r} shapes one prior: give it to a CurrentEstimator, not to an "
                             f"ensemble (whose members set their own)")
        self.config = config if config.ensemble is not None else replace(config, ensemble=EnsembleConfig())
        e = self.config.ensemble
        self.members = tuple(e.members)
        self.combine = e.combine
        self.forecast_score = e.forecast_score
        self.prior_weights = e.weights
        self.forgetting = float(e.forgetting)
        self.calibration_dof = float(e.calibration_dof)
        self.prior_dives = float(e.prior_dives)
        for name in self.members:   # every member's configuration must build (a bad option fails here, once)
            CurrentEstimator(self.member_config(name))

    def member_config(self, name: str) -> EstimatorConfig:
        """The CurrentEstimator configuration of member `name`: the shared options, its own prior.
        Without a latitude (none configured, and the agent has no frame origin to lend one) a
        member has no inertial term: there is no inertial period to give it."""
        prior = MEMBERS[name]
        if self.config.latitude_deg is None and "inertial" in prior.constituents:
            prior = replace(prior, constituents=tuple(c for c in prior.constituents if c != "inertial"))
        return replace(self.config, ensemble=None, prior=prior)

    # ----- fitted state -----
    def _fitted(self) -> _Fitted:
        state = self.__dict__.get("_state")
        if state is None:
            empty = np.empty((0, len(self.members)))
            state = _Fitted(tuple(CurrentEstimator(self.member_config(m)) for m in self.members), empty, empty, empty)
            self._state = state
        return state

    def copy(self) -> "Ensemble":
        out = object.__new__(Ensemble)
        out.__dict__ = dict(self.__dict__)
        if "_state" in out.__dict__:
            out._state = replace(self._state, members=tuple(m.copy() for m in self._state.members))
        return out

    @property
    def prior_(self) -> np.ndarray:
        p = np.array([self.prior_weights[m] for m in self.members], dtype=np.float64)
        return p / p.sum()

    def _weights(self, log_densities: np.ndarray) -> np.ndarray:
        if self.combine == "bma":
            return dma_weights(log_densities, self.prior_, self.forgetting)
        return stacking_weights(log_densities, self.prior_, self.prior_dives)

    def _now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(weights, weights of the drift forecasts' means, covariance scale per member) after
        every dive scored so far."""
        state = self._fitted()
        scale, dof = calibration(state.z2, self.calibration_dof)
        weights = self._weights(state.log_densities)
        forecast = weights if self.forecast_score == "own" else self._weights(state.mean_log_densities)
        return weights, forecast, scale * dof / (dof - 2.0)

    @property
    def weights_(self) -> dict[str, float]:
        """Each member's weight now (from its calibrated densities of every dive scored so far):
        in the field and in every covariance."""
        return dict(zip(self.members, self._now()[0].tolist()))

    @property
    def forecast_weights_(self) -> dict[str, float]:
        """Each member's weight now in the mean of a drift forecast (from its forecasts' means)."""
        return dict(zip(self.members, self._now()[1].tolist()))

    @property
    def calibration_(self) -> dict[str, float]:
        """Each member's covariance scale now (> 1: it has been overconfident)."""
        return dict(zip(self.members, self._now()[2].tolist()))

    @property
    def members_(self) -> dict[str, CurrentEstimator]:
        return dict(zip(self.members, self._fitted().members))

    @property
    def leader_(self) -> CurrentEstimator:
        """The member with the largest weight."""
        return self._fitted().members[int(np.argmax(self._now()[0]))]

    @property
    def results_(self) -> list[CycleResult]:
        return list(self._fitted().results)

    @property
    def n_cycles_(self) -> int:
        return len(self._fitted().results)

    @property
    def latest_time_s_(self) -> float:
        return self._fitted().members[0].latest_time_s_

    @property
    def varies_in_time(self) -> bool:
        return any(m.varies_in_time for m in self._fitted().members)

    @property
    def learn_speed_scale(self) -> bool:
        return bool(self.config.learn_speed_scale)

    @property
    def needs_latitude(self) -> bool:
        return any("inertial" in MEMBERS[m].constituents for m in self.members)

    @property
    def speed_scale_(self) -> float:
        return self.leader_.speed_scale_

    @property
    def heading_bias_rad_(self) -> float:
        return self.leader_.heading_bias_rad_

    @property
    def hyperparameters_(self) -> dict[str, float]:
        """The weights (`weight_<member>`), the forecast weights (`forecast_weight_<member>`), then
        the leading member's hyperparameters."""
        weights, forecast, _ = self._now()
        return ({f"weight_{m}": float(w) for m, w in zip(self.members, weights)}
                | {f"forecast_weight_{m}": float(w) for m, w in zip(self.members, forecast)}
                | self.leader_.hyperparameters_)

    # ----- updates -----
    def add_cycle(self, cycle: Cycle, learn: bool | None = None) -> CycleResult:
        """Every member solves the dive; the result's forecast is the mixture of the members'
        calibrated forecasts with the weights (and forecast weights) before this dive; then the
        dive is scored, each member's density and its mean under that forecast's covariance.
        Atomic: on any exception the ensemble is unchanged."""
        state = self._fitted()
        weights, forecast_weights, cov_scale = self._now()
        scale, dof = calibration(state.z2, self.calibration_dof)
        members = tuple(m.copy() for m in state.members)
        scored = members[0].n_cycles_ > 0   # the first dive had nothing to be forecast from
        results = [m.add_cycle(cycle, learn=learn) for m in members]
        mean, cov = mixture(weights, [r.predicted_drift_en_m for r in results],
                            [c * r.predicted_drift_cov_m2 for c, r in zip(cov_scale, results)], forecast_weights)
        log_densities, z2, mean_log_densities = state.log_densities, state.z2, state.mean_log_densities
        if scored:
            d = cycle.drift_en_m
            dist = [mahalanobis2(d, r.predicted_drift_en_m, r.predicted_drift_cov_m2) for r in results]
            log_densities = np.vstack([log_densities, [student_log_density(d2 / c, ld + 2 * math.log(c), dof)
                                                       for (d2, ld), c in zip(dist, scale)]])
            z2 = np.vstack([z2, [d2 for d2, _ in dist]])
            shared = [mahalanobis2(d, r.predicted_drift_en_m, cov) for r in results]
            mean_log_densities = np.vstack([mean_log_densities, [student_log_density(d2, ld, dof) for d2, ld in shared]])
        self._state = candidate = replace(state, members=members, log_densities=log_densities, z2=z2,
                                          mean_log_densities=mean_log_densities)
        after = self._now()[0]
        lead = results[int(np.argmax(after))]
        result = replace(
            lead, index=len(state.results),
            current_en_mps=np.tensordot(after, [r.current_en_mps for r in results], axes=1),
            trajectory_en_m=np.tensordot(after, [r.trajectory_en_m for r in results], axes=1),
            segment_en_m=np.tensordot(after, [r.segment_en_m for r in results], axes=1),
            predicted_drift_en_m=mean, predicted_drift_cov_m2=cov,
            em_iterations=max(r.em_iterations for r in results), update_ms=sum(r.update_ms for r in results),
            hyperparameters=self.hyperparameters_)
        self._state = replace(candidate, results=state.results + (result,))
        return result

    def compact_cycle(self, cycle: Cycle) -> Cycle:
        return self._fitted().members[0].compact_cycle(cycle)

    def _each(self, update) -> None:
        """Apply `update` to a copy of every member; commit all or none."""
        state = self._fitted()
        members = tuple(m.copy() for m in state.members)
        for m in members:
            update(m)
        self._state = replace(state, members=members)

    def add_current_measurements(self, points_en_m, currents_en_mps, std_mps, time_s=None) -> None:
        """Direct current observations, given to every member (they are not scored)."""
        self._each(lambda m: m.add_current_measurements(points_en_m, currents_en_mps, std_mps, time_s))

    def learn_hyperparameters(self, maxiter: int = 60) -> dict[str, float]:
        """Every member re-learns its own hyperparameters. Atomic."""
        self._each(lambda m: m.learn_hyperparameters(maxiter))
        return self.hyperparameters_

    def refine(self, max_sweeps: int = 20, tol_m: float = 1.0) -> "Ensemble":
        self._each(lambda m: m.refine(max_sweeps, tol_m))
        return self

    # ----- queries -----
    def _mix(self, outputs, forecast: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The members' (mean, cov) outputs mixed; `forecast`: a drift forecast, its mean weighted
        by the forecast weights."""
        weights, forecast_weights, cov_scale = self._now()
        return mixture(weights, [o[0] for o in outputs], [c * o[1] for c, o in zip(cov_scale, outputs)],
                       forecast_weights if forecast else None)

    def predict(self, points_en_m, time_s=None) -> tuple[np.ndarray, np.ndarray]:
        """Mixture mean (N, 2) and covariance (N, 2, 2) of the current at points, at `time_s`
        (each member's covariance scaled by its calibration)."""
        return self._mix([m.predict(points_en_m, time_s) for m in self._fitted().members])

    def streamfunction(self, points_en_m, time_s=None) -> np.ndarray:
        return np.tensordot(self._now()[0], [m.streamfunction(points_en_m, time_s)
                                             for m in self._fitted().members], axes=1)

    def predict_drift(self, track_time_s, track_en_m, vehicle: str = "") -> tuple[np.ndarray, np.ndarray]:
        """Mixture of the members' calibrated drift forecasts of a planned dive (of `vehicle`)."""
        return self._mix([m.predict_drift(track_time_s, track_en_m, vehicle) for m in self._fitted().members],
                         forecast=True)

    def vehicle_errors(self, vehicle: str) -> dict[str, float]:
        """The leading member's learned speed scale and heading bias of a vehicle."""
        return self.leader_.vehicle_errors(vehicle)

    @property
    def vehicles_(self) -> tuple[str, ...]:
        return self._fitted().members[0].vehicles_


def make_estimator(config: EstimatorConfig | None = None):
    """The estimator a configuration describes: one CurrentEstimator when it has a prior (any prior
    option, e.g. `time_model`, in its `[estimator]` table), else the `Ensemble` of candidate priors."""
    config = config or EstimatorConfig()
    return Ensemble(config) if config.prior is None else CurrentEstimator(config)
