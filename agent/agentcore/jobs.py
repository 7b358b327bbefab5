"""Estimation work the core hands out, and the worker that does it (pure, no threads).

The core submits jobs (`UpdateJob` at a surfacing, `LearnJob` after it, `ReplanJob` when the
operator's plan was adopted); a driver runs `EstimationWorker.run(job)` -- live on one worker
thread, in replay inline -- strictly in order, and gives the result back to
`AgentCore.handle` as `EstimationDone`. The worker owns the estimator: nothing else touches it.

Never raises, never keeps a bad state: each job works on a copy of the estimate and commits it
only when everything came out finite; otherwise the last good estimate stays and the result
carries the error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.core.estimator_config import EstimatorConfig
from agent.core.geo import LocalFrame
from agent.estimation.compensate import compensate_plan
from agent.estimation.ensemble import make_estimator
from agent.navigation.steering import SteeringPlan, remaining_targets, steering_plan
from agent.recording.channels import field_grid_en_m


@dataclass(frozen=True)
class PlanRequest:
    """What compensating the intended plan needs, frozen at the time of the request."""

    intended: list
    current_seq: int
    frame: LocalFrame
    speed_mps: float
    accept_radius_m: float     # the autopilot's (or the configured) acceptance radius
    version: int               # the intent version it compensates (the scheduler drops stale plans)
    max_shift_legs: float | None = None
    item_radius: bool = False  # a waypoint's positive param2 is its own acceptance radius (PX4)

    def radii_m(self, seqs) -> list[float]:
        """The acceptance radius of each waypoint `seqs` names."""
        by_seq = {it.seq: it for it in self.intended}
        return [float(by_seq[s].param2) if self.item_radius and by_seq[s].param2 > 0 else self.accept_radius_m
                for s in seqs]


@dataclass(frozen=True)
class UpdateJob:
    index: int
    surfaced: object           # the detector's Surfaced event
    plan: PlanRequest | None
    origin_lat_deg: float | None = None   # the frame origin's latitude (the inertial term's default)
    fleet: bool = False        # another vehicle's dive (agentcore.fleet): not one of this vehicle's cycles


@dataclass(frozen=True)
class LearnJob:
    n_cycles: int


@dataclass(frozen=True)
class ReplanJob:
    plan: PlanRequest
    start_en_m: np.ndarray
    time_s: float


@dataclass(frozen=True)
class MeasureJob:
    time_s: np.ndarray         # (N,)
    points_en_m: np.ndarray    # (N, 2)
    currents_en_mps: np.ndarray
    std_mps: float
    origin_lat_deg: float | None = None


@dataclass
class MeasureResult:
    count: int
    error: str = ""
    hyperparameters: dict = field(default_factory=dict)
    grid_en_m: np.ndarray | None = None
    grid_mean: np.ndarray | None = None
    grid_cov: np.ndarray | None = None


@dataclass
class UpdateResult:
    index: int
    surfaced: object
    result: object = None            # CycleResult, None when the estimator refused the cycle
    error: str = ""
    hyperparameters: dict = field(default_factory=dict)
    current_mean: np.ndarray | None = None   # (2,) at the surfacing fix
    current_cov: np.ndarray | None = None
    grid_en_m: np.ndarray | None = None
    grid_mean: np.ndarray | None = None
    grid_cov: np.ndarray | None = None
    plan: SteeringPlan | None = None
    plan_error: str = ""
    plan_version: int = 0
    fleet: bool = False


@dataclass
class LearnResult:
    hyperparameters: dict | None = None    # None: not due
    error: str = ""


@dataclass
class ReplanResult:
    plan: SteeringPlan | None
    error: str
    version: int
    time_s: float


def _nonfinite(named) -> list[str]:
    return [name for name, a in named if not np.all(np.isfinite(a))]


def plan_after_surfacing(request: PlanRequest, start_en_m, field_model, start_time_s=None) -> SteeringPlan | None:
    """The compensated mission from `start_en_m` (None if no waypoint is left to fly); a field
    that changes in time is predicted from `start_time_s` on, at the times of the legs."""
    targets = remaining_targets(request.intended, request.current_seq, request.frame)
    if targets is None:
        return None
    radii = request.radii_m(targets.seqs)
    start = np.asarray(start_en_m, float)
    if len(set(radii)) == 1:
        aims = compensate_plan(field_model, start, targets.targets_en_m, request.speed_mps, radii[0],
                               max_shift_legs=request.max_shift_legs, start_time_s=start_time_s)
    else:   # waypoints with radii of their own: leg by leg, each from the previous one's arrival
        aims, t = [], start_time_s
        for target, radius in zip(targets.targets_en_m, radii):
            aims += compensate_plan(field_model, start, target[None], request.speed_mps, radius,
                                    max_shift_legs=request.max_shift_legs, start_time_s=t)
            start, t = aims[-1].predicted_arrival_en_m, None if t is None else t + aims[-1].duration_s
    return steering_plan(request.intended, targets, aims, request.frame)


class EstimationWorker:
    """Owns the estimator (`make_estimator` of the configuration: by default the ensemble of
    candidate priors) and runs jobs on it (see the module docstring)."""

    def __init__(self, config: EstimatorConfig | None = None, learn_every: int = 1):
        # re-learning is its own job, scheduled by the core
        self.config = replace(config or EstimatorConfig(), learn_every=0)
        self.estimator = make_estimator(self.config)
        self.learn_every = learn_every
        self._area: list[np.ndarray] = []
        self._cycles: list = []

    def _adopt_latitude(self, origin_lat_deg: float | None) -> None:
        """The inertial term's latitude from the frame origin (the EKF origin or the first good
        fix) when the configuration gives none; settled before the first observation, since
        the prior's inertial period depends on it."""
        if (not self.estimator.needs_latitude or self.config.latitude_deg is not None
                or origin_lat_deg is None or self._area):
            return
        self.config = replace(self.config, latitude_deg=float(origin_lat_deg))
        self.estimator = make_estimator(self.config)

    def _hyperparameters(self) -> dict:
        """The estimate's hyperparameters; {} while its prior cannot be built (no latitude yet)."""
        try:
            return dict(self.estimator.hyperparameters_)
        except ValueError:
            return {}

    @property
    def latitude_deg(self) -> float | None:
        """The latitude the inertial term uses (configured or adopted); None before either."""
        return self.config.latitude_deg

    def _with_speed_scale(self):
        """The estimate, learning the speed scale from now on (rebuilt from the cycles so far):
        a dive dead-reckoned at a nominal speed has an unknown scale the drifts reveal. The
        user's explicit `learn_speed_scale` is left alone."""
        if self.estimator.learn_speed_scale or self.config.learn_speed_scale is not None:
            return self.estimator.copy()
        rebuilt = make_estimator(replace(self.config, learn_speed_scale=True))
        for cycle in self._cycles:
            rebuilt.add_cycle(cycle, learn=False)
        return rebuilt

    def run(self, job):
        if isinstance(job, UpdateJob):
            return self._update(job)
        if isinstance(job, LearnJob):
            return self._learn(job)
        if isinstance(job, MeasureJob):
            return self._measure(job)
        if isinstance(job, ReplanJob):
            plan, error = self._plan(job.plan, job.start_en_m, job.time_s)
            return ReplanResult(plan, error, job.plan.version, job.time_s)
        raise TypeError(f"estimation worker: unknown job {type(job).__name__}")

    def _update(self, job: UpdateJob) -> UpdateResult:
        cycle = job.surfaced.cycle
        self._adopt_latitude(job.origin_lat_deg)
        try:
            if job.surfaced.speed_source == "nominal":
                candidate = self._with_speed_scale()
            else:
                candidate = self.estimator.copy()
            result = candidate.add_cycle(cycle, learn=False)
            area = self._area + [cycle.dr_en_m[0], cycle.fix_en_m]
            mean, cov = candidate.predict(cycle.fix_en_m)
            grid = field_grid_en_m(np.array(area))
            gmean, gcov = candidate.predict(grid)
            bad = _nonfinite((("forecast", result.predicted_drift_en_m),
                              ("forecast covariance", result.predicted_drift_cov_m2), ("current", mean),
                              ("current covariance", cov), ("field", gmean), ("field covariance", gcov)))
            if bad:
                raise FloatingPointError(f"non-finite {', '.join(bad)}")
        except Exception as exc:  # refused (ValueError) or failed: the estimate stays as it was
            error = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            return UpdateResult(job.index, job.surfaced, error=error, hyperparameters=self._hyperparameters(),
                                fleet=job.fleet)
        self.estimator = candidate
        if not job.fleet:   # the field map follows this vehicle's own dives
            self._area = area
        self._cycles.append(candidate.compact_cycle(cycle))   # enough for a rebuild, bit for bit
        up = UpdateResult(job.index, job.surfaced, result, "", dict(candidate.hyperparameters_), mean[0], cov[0],
                          grid, gmean, gcov, fleet=job.fleet)
        if job.plan is not None:
            up.plan, up.plan_error = self._plan(job.plan, cycle.fix_en_m, cycle.surface_time_s)
            up.plan_version = job.plan.version
        return up

    def _plan(self, request: PlanRequest, start_en_m, time_s: float) -> tuple[SteeringPlan | None, str]:
        try:
            plan = plan_after_surfacing(request, start_en_m, self.estimator,
                                        time_s if self.estimator.varies_in_time else None)
            if plan is not None and not all(np.all(np.isfinite(a.aim_en_m)) for a in plan.aims):
                raise FloatingPointError("non-finite aim point")
        except Exception as exc:
            return None, f"{type(exc).__name__}: {exc}"
        return plan, ""

    def _learn(self, job: LearnJob) -> LearnResult:
        n = job.n_cycles
        if not (self.learn_every and n and n % self.learn_every == 0):
            return LearnResult()
        candidate = self.estimator.copy()
        try:
            hyper = candidate.learn_hyperparameters()
            probe = candidate.predict(np.zeros((1, 2)))
            if not (all(math.isfinite(v) for v in hyper.values()) and all(np.all(np.isfinite(a)) for a in probe)):
                raise FloatingPointError(f"non-finite hyperparameters or estimate: {hyper}")
        except Exception as exc:
            return LearnResult(error=f"{type(exc).__name__}: {exc}")
        self.estimator = candidate
        return LearnResult(dict(hyper))

    def _measure(self, job: MeasureJob) -> MeasureResult:
        self._adopt_latitude(job.origin_lat_deg)
        candidate = self.estimator.copy()
        try:
            candidate.add_current_measurements(job.points_en_m, job.currents_en_mps, job.std_mps, time_s=job.time_s)
            area = self._area + list(job.points_en_m)
            grid = field_grid_en_m(np.array(area))
            gmean, gcov = candidate.predict(grid)
            bad = _nonfinite((("field", gmean), ("field covariance", gcov)))
            if bad:
                raise FloatingPointError(f"non-finite {', '.join(bad)}")
        except Exception as exc:
            return MeasureResult(len(job.time_s), error=f"{type(exc).__name__}: {exc}")
        self.estimator, self._area = candidate, area
        return MeasureResult(len(job.time_s), "", dict(candidate.hyperparameters_), grid, gmean, gcov)
