"""The current estimator: GP-EM per surfacing, with the past kept as integral observations.

`CurrentEstimator` follows scikit-learn's habits: the constructor only stores parameters, the
fitted state (names ending in an underscore) is created on first use, `copy()` gives an
independent estimator, and every update computes first and commits last, so an exception or a
refused cycle leaves the estimator exactly as it was. Two ways to keep the past:

- mode="integral" (default): each finished dive stays a drift observation, a time integral of
  the field along its corrected track (nodes in space and time): 2 numbers per dive, exact for
  the first dive, and it never collapses the variance along old tracks.
- mode="paper": the paper's Alg. 1, each dive's final (P, W) becomes pseudo-targets.

The prior is a spatial kernel, optionally times a coherence factor in time (`time_model`),
plus optional quasi-periodic terms for tidal constituents and the inertial oscillation
(`constituents`); see `agent.estimation.prior`. With `learn_speed_scale` the drifts also
carry the vehicle's through-water speed-scale error and heading bias as two Gaussian unknowns.

`DacEstimator` is the depth-averaged-current baseline (one uniform current = last drift /
last dive duration) with the same API.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.core.estimator_config import EstimatorConfig, PriorConfig
from agent.core.records import MAX_DRIFT_SPEED_MPS, Cycle, CycleResult
from agent.estimation.em import Segments, em_cycle, quadrature_nodes, segment_cycle, segment_track, trajectory
from agent.estimation.gp import DIRECT, DRIFT, FunctionalGP
from agent.estimation.observations import Observations
from agent.estimation.kernels import with_time
from agent.estimation.noise import dive_features, still_ends
from agent.estimation.prior import build_kernel, build_noise, learn, validate_prior_options
from agent.estimation.scalable import ScalableGP
from agent.estimation.vehicles import Vehicles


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


@dataclass(frozen=True)
class _Dive:
    seg: Segments
    cycle: Cycle           # its ends only (`_ends`): the track lives on resampled in `seg`
    features: np.ndarray   # what its drift's error grows with (noise.FEATURES), forecast std at solve time

    @property
    def vehicle(self) -> str:
        return self.cycle.vehicle


def _ends(cycle: Cycle) -> Cycle:
    """The cycle with only the first and last track samples: the same drift, duration and fix
    stds, without holding every telemetry sample of every dive for the whole mission."""
    return replace(cycle, time_s=cycle.time_s[[0, -1]], dr_en_m=cycle.dr_en_m[[0, -1]])


@dataclass(frozen=True)
class _Fitted:
    """Everything an update changes, replaced as a whole on commit."""

    gp: FunctionalGP
    kernel0: object  # the configured prior (centre of the hyperparameter priors)
    noise0: object  # the configured drift-noise prior (noise.DriftNoise)
    results: tuple = ()
    dives: tuple = ()
    direct: tuple = ()  # (points (N, 3), currents, std) batches
    latest_time_s: float | None = None
    vehicles: Vehicles = Vehicles()   # whose dives: each vehicle's linear unknowns and noise part


class CurrentEstimator:
    """Online ocean-current estimate from surfacing drifts (Lee et al. 2019 GP-EM).

    `config` (an `EstimatorConfig`, whose fields document every option) with its `prior` (default:
    `PriorConfig()`); keyword `options` are its fields by name, over `config`
    (`CurrentEstimator(time_model="se", learn_every=0)`). `clock` is an optional zero-argument
    callable (seconds) used to time `update_ms`; without one `update_ms` is 0 (the core reads no
    clock; a driver that wants timings passes one).
    """

    def __init__(self, config: EstimatorConfig | None = None, *, clock=None, **options):
        config = EstimatorConfig.from_options(options, config)
        if config.ensemble is not None:
            raise ValueError(f"{sorted(config.to_dict())}: an ensemble's options go to an Ensemble, not to one "
                             f"CurrentEstimator")
        self.config = config if config.prior is not None else replace(config, prior=PriorConfig())
        self.clock = clock
        validate_prior_options(self.config)

    # ----- fitted state -----
    def _fitted(self) -> _Fitted:
        state = self.__dict__.get("_state")
        if state is None:
            c = self.config
            kernel0, noise0 = build_kernel(c), build_noise(c)
            linear = self._linear_var() if self.learn_speed_scale else ()
            state = _Fitted(FunctionalGP(kernel0, noise0, linear), kernel0, noise0,
                            vehicles=Vehicles(linear=("",) if linear else ()))
            self._state = state
        return state

    def _linear_var(self) -> tuple[float, float]:
        """Prior variances of one vehicle's speed-scale error and heading bias."""
        return self.config.speed_scale_std**2, self.config.heading_bias_std_rad**2

    def _admit(self, state: _Fitted, vehicle: str) -> _Fitted:
        """The state with `vehicle`'s unknowns and noise part in it (agent.estimation.vehicles)."""
        vehicles, gp, noise0 = state.vehicles.admit(vehicle, state.gp, state.noise0, self.learn_speed_scale,
                                                    self._linear_var())
        return state if vehicles is state.vehicles else replace(state, vehicles=vehicles, gp=gp, noise0=noise0)

    def copy(self) -> "CurrentEstimator":
        """An independent estimator: updating the copy never changes this one (and vice versa)."""
        out = object.__new__(CurrentEstimator)
        out.__dict__ = dict(self.__dict__)
        if "_state" in out.__dict__:
            out._state = replace(self._state, gp=self._state.gp.copy())
        return out

    @property
    def varies_in_time(self) -> bool:
        """Whether the prior lets the field change in time (forecasts then need their times)."""
        return self.config.prior.time_model != "static" or bool(self.config.prior.constituents)

    @property
    def needs_latitude(self) -> bool:
        """Whether the prior has an inertial term (its period needs the latitude)."""
        return "inertial" in self.config.prior.constituents

    @property
    def learn_speed_scale(self) -> bool:
        """Whether the drifts carry the speed-scale error and heading bias as unknowns."""
        return bool(self.config.learn_speed_scale)

    @property
    def gp_(self) -> FunctionalGP:
        return self._fitted().gp

    @property
    def results_(self) -> list[CycleResult]:
        return list(self._fitted().results)

    @property
    def n_cycles_(self) -> int:
        return len(self._fitted().results)

    @property
    def latest_time_s_(self) -> float:
        """Time predictions default to: the latest surfacing (or measurement) time, 0 before any."""
        t = self._fitted().latest_time_s
        return 0.0 if t is None else t

    @property
    def speed_scale_(self) -> float:
        """Learned ratio of the true through-water speed to the one dead reckoning used (1 if not learned)."""
        return self._scale_and_bias()[0][0]

    @property
    def speed_scale_std_(self) -> float:
        return self._scale_and_bias()[1][0]

    @property
    def heading_bias_rad_(self) -> float:
        """Learned heading bias (true course minus DR course, counter-clockwise positive)."""
        return self._scale_and_bias()[0][1]

    @property
    def heading_bias_std_rad_(self) -> float:
        return self._scale_and_bias()[1][1]

    def _scale_and_bias(self, vehicle: str = "") -> tuple[tuple[float, float], tuple[float, float]]:
        """((scale, bias), their stds) of a vehicle. The linear unknowns (a, b) move a dive's end by
        (1 + a) d + b R90 d = s R(beta) d: exactly a scale s = |(1 + a, b)| and a turn
        beta = atan2(b, 1 + a), whatever their size; the stds are propagated to first order."""
        k = self._fitted().vehicles.pair(vehicle)
        if k is None:
            return (1.0, 0.0), (0.0, 0.0)
        mean, cov = self._linear()
        c, b = 1.0 + float(mean[k]), float(mean[k + 1])
        scale = math.hypot(c, b)
        jac = np.array([[c / scale, b / scale], [-b / scale**2, c / scale**2]])
        var = np.diag(jac @ cov[k:k + 2, k:k + 2] @ jac.T)
        return (scale, math.atan2(b, c)), (float(np.sqrt(var[0])), float(np.sqrt(var[1])))

    @property
    def vehicles_(self) -> tuple[str, ...]:
        """The other vehicles whose dives the estimate holds, in the order they arrived."""
        v = self._fitted().vehicles
        return tuple(dict.fromkeys(x for x in v.linear + v.noise if x))

    def vehicle_errors(self, vehicle: str) -> dict[str, float]:
        """A vehicle's learned speed scale and heading bias (rad) with their stds."""
        (scale, bias), (scale_std, bias_std) = self._scale_and_bias(vehicle)
        return {"speed_scale": scale, "speed_scale_std": scale_std, "heading_bias_rad": bias,
                "heading_bias_std_rad": bias_std}

    def _linear(self):
        return self._fitted().gp.linear_posterior()

    @property
    def hyperparameters_(self) -> dict[str, float]:
        gp = self._fitted().gp
        noise = gp.noise
        out = gp.kernel.hyperparameters() | {f"noise_{k}": v for k, v in noise.hyperparameters().items()}
        if self.learn_speed_scale:
            out |= {"speed_scale": self.speed_scale_, "speed_scale_std": self.speed_scale_std_,
                    "heading_bias_rad": self.heading_bias_rad_, "heading_bias_std_rad": self.heading_bias_std_rad_}
        for vehicle in self.vehicles_:
            out |= {f"{k}_{vehicle}": v for k, v in self.vehicle_errors(vehicle).items()}
        return out

    def _drift_noise_var(self, gp: FunctionalGP, cycle: Cycle, drift_m: float, features) -> float:
        gps_var = cycle.start_std_m**2 + cycle.fix_std_m**2
        if self.config.mode == "paper":
            return gps_var
        return float(gp.noise.var_m2(gps_var, features, drift_m))

    # ----- updates -----
    def add_cycle(self, cycle: Cycle, learn: bool | None = None) -> CycleResult:
        """Solve one dive by GP-EM, keep it, and return what was learned from it.

        `learn=None` follows `learn_every`; re-learning is not counted in `update_ms`.
        Atomic: on any exception the estimator is unchanged.
        """
        c = self.config
        validate_cycle(cycle, c.max_drift_speed_mps)
        t0 = self.clock() if self.clock else 0.0
        state = self._admit(self._fitted(), cycle.vehicle)
        gp, vehicles = state.gp, state.vehicles
        seg = segment_cycle(cycle, c.n_segments)
        own = dict(design=vehicles.design(seg.design, cycle.vehicle), pair=vehicles.pair(cycle.vehicle))
        forecast = em_cycle(gp, seg, None, max_iter=c.max_em_iter, tol_m=c.em_tol_m, **own)
        predicted = forecast.drift_mean_en_m if gp.n_obs else np.zeros(2)
        forecast_std = float(np.sqrt(0.5 * np.trace(forecast.drift_cov_m2)))
        features = dive_features(cycle.time_s, cycle.dr_en_m, seg.path_length_m, forecast_std)
        noise_features = vehicles.features(features, cycle.vehicle)
        pred_var = self._drift_noise_var(gp, cycle, float(np.hypot(*predicted)), noise_features)
        predicted_cov = forecast.drift_cov_m2 + pred_var * np.eye(2)
        drift = cycle.drift_en_m
        noise_var = self._drift_noise_var(gp, cycle, float(np.hypot(*drift)), noise_features)
        fit = em_cycle(gp, seg, drift, noise_var, c.max_em_iter, c.em_tol_m, warm=forecast.last_eval, **own)
        new_gp = gp.copy()
        dive = _Dive(seg, _ends(cycle), features)
        if c.mode == "paper":
            var = c.pseudo_std_mps**2
            for p, w in zip(np.column_stack([fit.mid_en_m, seg.mid_time_s]), fit.current_en_mps):
                new_gp.add(p[None], [1.0], w, kind=DIRECT, fixed_var_m2=(var, var))
        else:
            self._add_dive(new_gp, vehicles, dive, fit.boundary_en_m, fit.mid_en_m)
            new_gp = self._scaled(new_gp)
        update_ms = 1e3 * (self.clock() - t0) if self.clock else 0.0
        candidate = self.copy()
        result = CycleResult(
            index=len(state.results), segment_dt_s=seg.dt_s, segment_en_m=fit.mid_en_m,
            current_en_mps=fit.current_en_mps, trajectory_en_m=fit.boundary_en_m, drift_en_m=drift,
            predicted_drift_en_m=predicted, predicted_drift_cov_m2=predicted_cov,
            em_iterations=fit.iterations, update_ms=update_ms)
        latest = cycle.surface_time_s if state.latest_time_s is None else max(state.latest_time_s, cycle.surface_time_s)
        candidate._state = replace(state, gp=new_gp, dives=state.dives + (dive,), latest_time_s=latest)
        result = replace(result, hyperparameters=candidate.hyperparameters_)
        candidate._state = replace(candidate._state, results=state.results + (result,))
        n = len(candidate._state.results)
        if learn if learn is not None else (c.learn_every and n % c.learn_every == 0):
            candidate.learn_hyperparameters()
        self._state = candidate._state
        return result

    def compact_cycle(self, cycle: Cycle) -> Cycle:
        """The cycle with its track kept only at the times `add_cycle` reads it (the segments'
        boundaries and midpoints, 2 n_segments + 1 samples): an estimator with this one's
        `n_segments` gets exactly the same result from it as from the whole telemetry track,
        so a caller that keeps cycles to rebuild an estimate can keep these instead. The samples
        where the track's still ends meet its motion are kept too (the noise's surface time)."""
        t = cycle.time_s
        m = self.config.n_segments
        boundary = np.linspace(t[0], t[-1], m + 1)   # as `segment_track` cuts it
        cuts = np.empty(2 * m + 1)
        cuts[0::2] = boundary
        cuts[1::2] = 0.5 * (boundary[:-1] + boundary[1:])
        h, k = still_ends(t, cycle.dr_en_m)
        ends = t[[i for i in (h, h + 1, k - 1, k) if 0 <= i < len(t)]]
        times = np.union1d(cuts, ends)
        dr = np.column_stack([np.interp(times, t, cycle.dr_en_m[:, 0]), np.interp(times, t, cycle.dr_en_m[:, 1])])
        return replace(cycle, time_s=times, dr_en_m=dr)

    def _scaled(self, gp):
        """`gp` in the scalable form once it holds `scalable_from` observations (integral mode)."""
        c = self.config
        if isinstance(gp, FunctionalGP) and c.mode == "integral" and c.scalable_from and gp.n_obs >= c.scalable_from:
            return ScalableGP.from_observations(gp)
        return gp

    def _add_dive(self, gp: FunctionalGP, vehicles: Vehicles, dive: _Dive, boundary, mid) -> None:
        nodes, weights = quadrature_nodes(dive.seg, boundary, self.config.store_nodes, mid)
        cycle = dive.cycle
        gps_var = cycle.start_std_m**2 + cycle.fix_std_m**2
        gp.add(nodes, weights, cycle.drift_en_m, kind=DRIFT, fixed_var_m2=(gps_var, gps_var),
               features=vehicles.features(dive.features, dive.vehicle),
               design=vehicles.design(dive.seg.design, dive.vehicle) if gp.n_linear else None)

    @staticmethod
    def _add_direct(gp: FunctionalGP, points, currents, std) -> None:
        for p, w, s in zip(points, currents, std):
            gp.add(p[None], [1.0], w, kind=DIRECT, fixed_var_m2=s**2)

    def add_current_measurements(self, points_en_m, currents_en_mps, std_mps, time_s=None) -> None:
        """Direct current observations (ADCP, mooring, forecast) at points, per-axis std in m/s.

        `time_s` (scalar or one per point) is when they were measured; default: the latest
        surfacing time (the measurements count as "now")."""
        points = np.asarray(points_en_m, dtype=np.float64).reshape(-1, 2)
        currents = np.asarray(currents_en_mps, dtype=np.float64).reshape(-1, 2)
        if len(points) != len(currents):
            raise ValueError(f"{len(points)} points but {len(currents)} currents")
        std = np.asarray(std_mps, dtype=np.float64)
        std = np.broadcast_to(std[..., None] if std.ndim == 1 and std.shape[0] != 2 else std, (len(points), 2))
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(currents)) and np.all(std > 0)):
            raise ValueError("current measurements need finite points and currents and positive std")
        state = self._fitted()
        pts = with_time(points, self.latest_time_s_ if time_s is None else time_s)
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"current measurement times must be finite, got {time_s!r}")
        gp = state.gp.copy()
        self._add_direct(gp, pts, currents, std)
        gp = self._scaled(gp)
        latest = float(pts[:, 2].max()) if state.latest_time_s is None else max(state.latest_time_s, float(pts[:, 2].max()))
        self._state = replace(state, gp=gp, direct=state.direct + ((pts, currents, std),), latest_time_s=latest)

    def learn_hyperparameters(self, maxiter: int = 60) -> dict[str, float]:
        """MAP-II (type-II maximum likelihood with weak priors) of the kernel and drift-noise
        scales on the recent observations, from several starts. Atomic."""
        state = self._fitted()
        gp = state.gp
        if gp.n_obs == 0 or self.config.mode == "paper":
            return self.hyperparameters_
        window = gp.subset(slice(max(0, gp.n_obs - self.config.learn_window), None))
        found = learn(window, state.kernel0, state.noise0, self.config.prior.length_starts_m, maxiter)
        if found is not None:
            self._state = replace(state, gp=gp.with_hyperparameters(*found))
        return self.hyperparameters_

    def refine(self, max_sweeps: int = 20, tol_m: float = 1.0) -> "CurrentEstimator":
        """Batch (non-Markov) EM: re-solve every dive's trajectory jointly with all drifts. Atomic."""
        state = self._fitted()
        if self.config.mode != "integral" or not state.dives:
            return self
        currents = [r.current_en_mps for r in state.results]
        linear = state.gp.linear_posterior()[0]
        own = self._own_linear(state.vehicles)
        for _ in range(max_sweeps):
            gp = self._rebuild(state, currents, linear)
            moved = 0.0
            new_currents = []
            for dive, w_old in zip(state.dives, currents):
                _, mid = trajectory(dive.seg, w_old, own(linear, dive))
                w = gp.mean_and_cross(np.column_stack([mid, dive.seg.mid_time_s]))[0].reshape(-1, 2)
                new_linear = gp.linear_posterior()[0]
                step = trajectory(dive.seg, w, own(new_linear, dive))[0] - trajectory(dive.seg, w_old,
                                                                                     own(linear, dive))[0]
                moved = max(moved, float(np.max(np.hypot(*step.T))))
                new_currents.append(w)
            currents, linear = new_currents, gp.linear_posterior()[0]
            if moved < tol_m:
                break
        gp = self._rebuild(state, currents, linear)
        results = list(state.results)
        for i, (dive, w) in enumerate(zip(state.dives, currents)):
            boundary, mid = trajectory(dive.seg, w, own(linear, dive))
            results[i] = replace(results[i], current_en_mps=w, trajectory_en_m=boundary, segment_en_m=mid)
        self._state = replace(state, gp=gp, results=tuple(results))
        return self

    @staticmethod
    def _own_linear(vehicles: Vehicles):
        """f(linear unknowns, dive) -> the dive's own vehicle's pair of them (empty if it has none)."""
        def own(linear, dive):
            k = vehicles.pair(dive.vehicle)
            return linear[:0] if k is None else linear[k:k + 2]
        return own

    def _rebuild(self, state: _Fitted, currents, linear):
        scalable = isinstance(state.gp, ScalableGP)   # its observations are stored first, factorised once
        gp = (Observations if scalable else FunctionalGP)(state.gp.kernel, state.gp.noise, state.gp.linear_var)
        own = self._own_linear(state.vehicles)
        for dive, w in zip(state.dives, currents):
            self._add_dive(gp, state.vehicles, dive, *trajectory(dive.seg, w, own(linear, dive)))
        for direct in state.direct:
            self._add_direct(gp, *direct)
        return ScalableGP.from_observations(gp) if scalable else gp

    # ----- queries -----
    def _at(self, points_en_m, time_s) -> np.ndarray:
        return with_time(np.asarray(points_en_m, dtype=np.float64).reshape(-1, 2),
                         self.latest_time_s_ if time_s is None else time_s)

    def predict(self, points_en_m, time_s=None) -> tuple[np.ndarray, np.ndarray]:
        """Current mean (N, 2) m/s and per-point 2x2 covariance (N, 2, 2) at ENU points, at
        `time_s` (scalar or (N,); default: the latest surfacing)."""
        return self._fitted().gp.predict(self._at(points_en_m, time_s))

    def streamfunction(self, points_en_m, time_s=None) -> np.ndarray:
        """Posterior mean streamfunction (m^2/s) for kernels that define one, at `time_s`."""
        return self._fitted().gp.stream_mean(self._at(points_en_m, time_s))

    def predict_drift(self, track_time_s, track_en_m, vehicle: str = "") -> tuple[np.ndarray, np.ndarray]:
        """Forecast drift (fix minus DR end) of a planned dive: mean (2,) m and covariance (2, 2) m^2.

        `track_en_m` is the planned dead-reckoned track at `track_time_s` (future times, from
        the dive's start). The current is integrated along the predicted true path at the
        predicted times (EM without a fix); the speed-scale and heading-bias estimates are
        included when learned. The covariance is the field's and those unknowns' posterior
        plus the dead-reckoning/model noise of a dive that long (no GPS term). `vehicle`: whose
        dive (its own errors and noise; "" the agent's vehicle)."""
        t = np.asarray(track_time_s, dtype=np.float64).reshape(-1)
        dr = np.asarray(track_en_m, dtype=np.float64).reshape(-1, 2)
        if len(t) < 2 or len(t) != len(dr) or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(dr)):
            raise ValueError(f"predict_drift needs >= 2 finite track samples at increasing times, got {len(t)} times, "
                             f"{len(dr)} positions")
        state = self._admit(self._fitted(), vehicle)   # a vehicle not seen yet: its prior errors
        gp, vehicles = state.gp, state.vehicles
        c = self.config
        seg = segment_track(t, dr, c.n_segments)
        res = em_cycle(gp, seg, None, max_iter=c.max_em_iter, tol_m=c.em_tol_m,
                       design=vehicles.design(seg.design, vehicle), pair=vehicles.pair(vehicle))
        mean = res.drift_mean_en_m if gp.n_obs else np.zeros(2)
        std = float(np.sqrt(0.5 * np.trace(res.drift_cov_m2)))
        features = vehicles.features(dive_features(t, dr, seg.path_length_m, std), vehicle)
        var = float(gp.noise.var_m2(0.0, features, float(np.hypot(*mean))))
        return mean, res.drift_cov_m2 + var * np.eye(2)


class DacEstimator:
    """Depth-averaged-current baseline: one uniform current = last drift / last dive duration."""

    def __init__(self, max_drift_speed_mps: float = MAX_DRIFT_SPEED_MPS):
        self.max_drift_speed_mps = max_drift_speed_mps

    @property
    def results_(self) -> list[CycleResult]:
        return list(self.__dict__.get("_results", ()))

    @property
    def current_en_mps_(self) -> np.ndarray:
        return self.__dict__.get("_current", np.zeros(2)).copy()

    @property
    def var_mps2_(self) -> float:
        return self.__dict__.get("_var", 0.0)

    @property
    def n_cycles_(self) -> int:
        return len(self.results_)

    @property
    def hyperparameters_(self) -> dict[str, float]:
        return {}

    def copy(self) -> "DacEstimator":
        out = object.__new__(DacEstimator)
        out.__dict__ = dict(self.__dict__)
        return out

    def add_cycle(self, cycle: Cycle, learn: bool | None = None) -> CycleResult:
        validate_cycle(cycle, self.max_drift_speed_mps)
        duration = cycle.duration_s
        predicted = self.current_en_mps_ * duration
        current = cycle.drift_en_m / duration
        var = (cycle.start_std_m**2 + cycle.fix_std_m**2) / duration**2
        seg = segment_cycle(cycle, 1)
        w = current[None, :]
        boundary, mid = trajectory(seg, w)
        result = CycleResult(
            index=self.n_cycles_, segment_dt_s=seg.dt_s, segment_en_m=mid, current_en_mps=w,
            trajectory_en_m=boundary, drift_en_m=cycle.drift_en_m, predicted_drift_en_m=predicted,
            predicted_drift_cov_m2=np.eye(2) * var * duration**2, em_iterations=0, update_ms=0.0)
        self._results, self._current, self._var = tuple(self.results_) + (result,), current, var
        return result

    def learn_hyperparameters(self) -> dict[str, float]:
        return {}

    def predict(self, points_en_m, time_s=None):
        n = len(np.asarray(points_en_m).reshape(-1, 2))
        return np.tile(self.current_en_mps_, (n, 1)), np.tile(np.eye(2) * self.var_mps2_, (n, 1, 1))

    def predict_drift(self, track_time_s, track_en_m):
        t = np.asarray(track_time_s, dtype=np.float64).reshape(-1)
        duration = float(t[-1] - t[0])
        return self.current_en_mps_ * duration, np.eye(2) * self.var_mps2_ * duration**2
