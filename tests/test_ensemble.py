"""The ensemble of candidate priors: its weights, its mixture, and that it forecasts before the fix."""

import itertools
import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal, multivariate_t

from agent.estimation.ensemble import (
    MEMBERS, Ensemble, calibration, dma_weights, make_estimator, mahalanobis2, mixture, stacking_weights,
    student_log_density,
)
from agent.core.estimator_config import EstimatorConfig
from agent.estimation.estimator import CurrentEstimator
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route


class WanderingCurrent:
    """A uniform current that wanders in time (piecewise linear through random values every
    `step_s`): nothing in space to learn, everything in the last dives -- persistence's world."""

    def __init__(self, seed=0, step_s=6 * 3600.0, mean_mps=(0.1, 0.05), spread_mps=0.08, days=10):
        rng = np.random.default_rng(seed)
        self.t = np.arange(0.0, days * 86400.0, step_s)
        walk = np.cumsum(rng.normal(0.0, spread_mps / 3, size=(len(self.t), 2)), axis=0)
        self.w = np.asarray(mean_mps) + walk

    def velocity(self, points_en_m, time_s=0.0):
        n = len(np.asarray(points_en_m).reshape(-1, 2))
        t = np.broadcast_to(np.asarray(time_s, dtype=float), (n,))
        return np.column_stack([np.interp(t, self.t, self.w[:, 0]), np.interp(t, self.t, self.w[:, 1])])

    def velocity_at(self, east_m, north_m, time_s=0.0):
        return tuple(self.velocity(np.array([[east_m, north_m]]), time_s)[0])


def glider_dives(flow, n, seed=0):
    route = square_route(4.5e3, (0.0, 0.0))
    sims = run_route(flow, np.roll(route, -1, axis=0), route[0], n, VehicleConfig(speed_mps=0.3, gps_std_m=5.0),
                     seed=seed)
    return [s.cycle for s in sims]


def test_stacking_weights_are_the_maximum_of_their_objective_on_the_simplex():
    rng = np.random.default_rng(1)
    lp = rng.normal(-10, 3, size=(6, 3))
    prior = np.array([0.5, 0.3, 0.2])
    w = stacking_weights(lp, prior, prior_dives=2.0)

    def objective(v):
        return np.sum(np.log(np.exp(lp) @ v)) + 2.0 * np.sum(prior * np.log(v))

    grid = [np.array([a, b, 1 - a - b]) for a, b in itertools.product(np.linspace(0.005, 0.995, 199), repeat=2)
            if a + b < 0.995]
    best = max(grid, key=objective)
    assert w.sum() == pytest.approx(1.0)
    assert objective(w) >= objective(best) - 1e-9
    np.testing.assert_allclose(w, best, atol=0.01)
    np.testing.assert_allclose(stacking_weights(np.empty((0, 3)), prior), prior)


def test_model_averaging_weights_are_posterior_probabilities_with_discounted_evidence():
    lp = np.log(np.array([[0.2, 0.1], [0.3, 0.05], [0.1, 0.4]]))
    prior = np.array([0.25, 0.75])
    evidence = prior * np.prod(np.exp(lp), axis=0)          # alpha = 1: Bayes' rule, dive after dive
    np.testing.assert_allclose(dma_weights(lp, prior, 1.0), evidence / evidence.sum(), rtol=1e-12)
    alpha = 0.7                                              # each earlier dive counts alpha times less
    log_w = alpha**3 * np.log(prior) + sum(alpha ** (2 - k) * lp[k] for k in range(3))
    np.testing.assert_allclose(dma_weights(lp, prior, alpha), np.exp(log_w) / np.exp(log_w).sum(), rtol=1e-12)
    np.testing.assert_allclose(dma_weights(np.empty((0, 2)), prior), prior)


def test_the_calibrated_density_is_the_student_t_and_learns_an_overconfident_scale():
    rng = np.random.default_rng(3)
    cov = np.array([[400.0, 120.0], [120.0, 900.0]])
    x, mean = np.array([35.0, -60.0]), np.array([5.0, 10.0])
    z2, log_det = mahalanobis2(x, mean, cov)
    for dof in (4.0, 9.0, 30.0):
        want = multivariate_t(loc=mean, shape=cov, df=dof).logpdf(x)
        assert student_log_density(z2, log_det, dof) == pytest.approx(want, rel=1e-12)
    # a member whose covariance is 4x too small: its errors' z^2 average 2 x 4; the scale finds 4
    errors = rng.multivariate_normal(np.zeros(2), 4.0 * cov, size=400)
    z2s = np.array([[mahalanobis2(e, np.zeros(2), cov)[0]] for e in errors])
    scale, dof = calibration(z2s, 4.0)
    assert dof == 4.0 + 2 * 400 and scale[0] == pytest.approx(4.0, rel=0.12)
    assert calibration(np.empty((0, 1)), 4.0)[0][0] == 1.0    # no dives: the prior's scale


def test_the_mixture_has_the_moments_of_samples_drawn_from_it():
    rng = np.random.default_rng(4)
    w = np.array([0.6, 0.3, 0.1])
    means = np.array([[0.0, 0.0], [300.0, -100.0], [-50.0, 400.0]])
    covs = np.array([[[100.0, 20.0], [20.0, 50.0]], [[400.0, 0.0], [0.0, 30.0]], [[60.0, -10.0], [-10.0, 90.0]]])
    pick = rng.choice(3, size=400_000, p=w)
    draws = np.concatenate([rng.multivariate_normal(means[i], covs[i], size=int(np.sum(pick == i))) for i in range(3)])
    mean, cov = mixture(w, means, covs)
    np.testing.assert_allclose(mean, draws.mean(axis=0), atol=1.5)
    np.testing.assert_allclose(cov, np.cov(draws.T), rtol=0.02, atol=30)
    # centred elsewhere (another set of weights for the mean): the draws' second moment about that point
    point, about = mixture(w, means, covs, mean_weights=[0.2, 0.5, 0.3])
    np.testing.assert_allclose(point, [0.2, 0.5, 0.3] @ means)
    dev = draws - point
    np.testing.assert_allclose(about, dev.T @ dev / len(draws), rtol=0.02, atol=30)


def test_each_forecast_is_the_mixture_of_the_members_calibrated_forecasts_with_the_weights_from_earlier_dives():
    """Prequential: dive k's forecast and its scores use dives 0..k-1 only; the members are exactly
    the CurrentEstimators their options build; a member's density is the Student-t of its errors,
    and the forecast's mean is weighted by each member's mean scored under the forecast's own
    covariance (the same Student-t for every member, so only the means count)."""
    cycles = glider_dives(DoubleGyre(0.2, 60e3, 0.3, (5e3, -8e3)), 5)
    ens = Ensemble(members=("persistence", "static"), learn_every=0, forgetting=0.8, calibration_dof=4.0)
    alone = {m: CurrentEstimator(ens.member_config(m)) for m in ens.members}
    log_w, log_f, z2_sum, n = np.log(ens.prior_), np.log(ens.prior_), np.zeros(2), 0

    def normalised(log):
        w = np.exp(log - log.max())
        return w / w.sum()

    for k, cycle in enumerate(cycles):
        w, f = normalised(log_w), normalised(log_f)
        np.testing.assert_allclose(list(ens.weights_.values()), w, rtol=1e-9)
        np.testing.assert_allclose(list(ens.forecast_weights_.values()), f, rtol=1e-9)
        scale = (4.0 + z2_sum) / (4.0 + 2 * n)
        res = ens.add_cycle(cycle)
        own = [alone[m].add_cycle(cycle) for m in ens.members]
        dof = 4.0 + 2 * n
        means = np.array([r.predicted_drift_en_m for r in own])
        mean = f @ means
        cov = sum(wi * (s * dof / (dof - 2) * r.predicted_drift_cov_m2 + np.outer(m - mean, m - mean))
                  for wi, s, r, m in zip(w, scale, own, means))
        np.testing.assert_allclose(res.predicted_drift_en_m, mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.predicted_drift_cov_m2, cov, rtol=1e-9)
        if k:   # the first dive had nothing to be forecast from: it is not scored
            lp = [multivariate_t(r.predicted_drift_en_m, s * r.predicted_drift_cov_m2, df=dof).logpdf(cycle.drift_en_m)
                  for s, r in zip(scale, own)]
            log_w = 0.8 * (log_w - log_w.max()) + lp
            lf = [multivariate_t(m, cov, df=dof).logpdf(cycle.drift_en_m) for m in means]
            log_f = 0.8 * (log_f - log_f.max()) + lf
            errors = [cycle.drift_en_m - r.predicted_drift_en_m for r in own]
            z2_sum += [e @ np.linalg.solve(r.predicted_drift_cov_m2, e) for e, r in zip(errors, own)]
            n += 1
    # the field mixes the members with the density weights; a drift forecast's mean with the forecast weights
    track_t = np.array([0.0, 3600.0, 7200.0]) + ens.latest_time_s_
    track = np.array([[0.0, 0.0], [1e3, 0.0], [2e3, 0.0]])
    each = [alone[m].predict_drift(track_t, track) for m in ens.members]
    np.testing.assert_allclose(ens.predict_drift(track_t, track)[0],
                               np.tensordot(list(ens.forecast_weights_.values()), [e[0] for e in each], axes=1),
                               rtol=1e-9, atol=1e-9)
    own_only = Ensemble(members=("persistence", "static"), learn_every=0, forecast_score="own")
    for cycle in cycles:
        own_only.add_cycle(cycle)
    assert own_only.forecast_weights_ == own_only.weights_ == pytest.approx(ens.weights_, rel=1e-9)


def test_the_weights_find_the_member_whose_world_it_is():
    """A steady gyre: the static field wins; a current that only wanders in time: persistence."""
    steady = Ensemble(members=("persistence", "static"))
    for c in glider_dives(DoubleGyre(0.3, 20e3, 0.4, (2e3, -1e3)), 9):
        steady.add_cycle(c)
    assert steady.weights_["static"] > 0.9, steady.weights_
    wander = Ensemble(members=("persistence", "static"))
    for c in glider_dives(WanderingCurrent(seed=3), 12, seed=2):
        wander.add_cycle(c)
    assert wander.weights_["persistence"] > 0.9, wander.weights_


def test_the_field_is_the_mixture_of_the_members_fields():
    ens = Ensemble(members=("persistence", "static", "spacetime"), learn_every=0)
    for c in glider_dives(DoubleGyre(0.2, 30e3, 0.1, (1e3, 1e3)), 4):
        ens.add_cycle(c)
    pts = np.array([[0.0, 0.0], [3e3, -2e3], [10e3, 5e3]])
    w = np.array(list(ens.weights_.values()))
    each = [m.predict(pts) for m in ens.members_.values()]
    mean, cov = ens.predict(pts)
    np.testing.assert_allclose(mean, np.tensordot(w, [e[0] for e in each], axes=1), rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    drift_mean, drift_cov = ens.predict_drift(np.array([0.0, 3600.0, 7200.0]) + ens.latest_time_s_,
                                              np.array([[0.0, 0.0], [1e3, 0.0], [2e3, 0.0]]))
    assert drift_mean.shape == (2,) and np.all(np.linalg.eigvalsh(drift_cov) > 0)


def test_a_refused_cycle_leaves_the_ensemble_as_it_was():
    ens = Ensemble(members=("persistence", "static"), learn_every=0)
    good = glider_dives(DoubleGyre(0.2, 30e3, 0.1, (1e3, 1e3)), 2)
    ens.add_cycle(good[0])
    before = (ens.weights_, ens.n_cycles_, ens.predict(np.zeros((1, 2)))[0].copy())
    bad = good[1].__class__(time_s=good[1].time_s, dr_en_m=good[1].dr_en_m, fix_en_m=good[1].fix_en_m + 1e6)
    with pytest.raises(ValueError, match="m/s of current"):
        ens.add_cycle(bad)
    assert (ens.weights_, ens.n_cycles_) == before[:2]
    np.testing.assert_array_equal(ens.predict(np.zeros((1, 2)))[0], before[2])


def test_make_estimator_builds_one_prior_or_the_ensemble_and_names_what_clashes():
    assert isinstance(make_estimator(EstimatorConfig()), Ensemble)
    assert isinstance(make_estimator(EstimatorConfig.from_options({"members": ["static"], "combine": "stacking"})),
                      Ensemble)
    single = make_estimator(EstimatorConfig.from_options({"time_model": "se"}))
    assert isinstance(single, CurrentEstimator) and single.config.prior.time_model == "se"
    with pytest.raises(ValueError, match="'time_model'.*'members'"):
        EstimatorConfig.from_options({"time_model": "se", "members": ["static"]})
    with pytest.raises(ValueError, match="unknown ensemble member 'oracle'"):
        Ensemble(members=("oracle",))
    with pytest.raises(ValueError, match="'length_m' shapes one prior"):
        Ensemble(length_m=10e3)
    with pytest.raises(ValueError, match="unknown combine rule 'vote'"):
        Ensemble(combine="vote")
    with pytest.raises(ValueError, match="unknown forecast_score 'median'"):
        Ensemble(forecast_score="median")
    with pytest.raises(ValueError, match="forgetting must be in"):
        Ensemble(forgetting=1.5)
    assert set(MEMBERS) >= {"persistence", "static", "spacetime", "tidal", "tidal-persistence"}


def test_hyperparameters_carry_the_weights_and_the_leader():
    ens = Ensemble(members=("persistence", "static"), learn_every=0)
    for c in glider_dives(DoubleGyre(0.2, 30e3, 0.1, (1e3, 1e3)), 3):
        ens.add_cycle(c)
    hyper = ens.hyperparameters_
    assert math.isclose(hyper["weight_persistence"] + hyper["weight_static"], 1.0)
    assert set(ens.leader_.hyperparameters_) <= set(hyper)
