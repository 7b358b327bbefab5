"""Time factors end at a finite horizon, and the GP skips observations beyond it exactly."""

import math

import numpy as np
import pytest

from agent.estimation.estimator import CurrentEstimator
from agent.estimation.gp import FunctionalGP
from agent.estimation.noise import DriftNoise
from agent.estimation.kernels import Incompressible, SpaceTime, Sum
from agent.estimation.time_factors import NEGLIGIBLE_FACTOR, Oscillation, TimeMatern12, TimeMatern52, TimeSE
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route

HOUR = 3600.0
DAY = 86400.0


@pytest.mark.parametrize("factor, formula", [
    (TimeSE(5 * HOUR), lambda dt: np.exp(-0.5 * (dt / (5 * HOUR)) ** 2)),
    (TimeMatern52(5 * HOUR), lambda dt: (1 + math.sqrt(5) * np.abs(dt) / (5 * HOUR)
                                         + 5 * dt**2 / (3 * (5 * HOUR) ** 2)) * np.exp(-math.sqrt(5) * np.abs(dt) / (5 * HOUR))),
    (TimeMatern12(5 * HOUR), lambda dt: np.exp(-np.abs(dt) / (5 * HOUR))),
    (Oscillation(12.42 * HOUR, 2 * DAY), lambda dt: np.cos(2 * np.pi * dt / (12.42 * HOUR)) * np.exp(-0.5 * (dt / (2 * DAY)) ** 2)),
])
def test_a_time_factor_is_its_formula_inside_the_horizon_and_exactly_zero_beyond(factor, formula):
    h = factor.horizon_s
    dt = np.concatenate([np.linspace(-3 * h, 3 * h, 2001), [h * (1 - 1e-9), -h * (1 - 1e-9)]])
    got, want = factor.factor(dt), formula(dt)
    inside = np.abs(dt) <= h
    np.testing.assert_allclose(got[inside], want[inside], rtol=1e-9, atol=0)
    assert np.all(got[~inside] == 0.0)
    # what is dropped is below the threshold: under float64 rounding of the variance it meets
    assert np.all(np.abs(want[~inside]) <= NEGLIGIBLE_FACTOR)
    assert abs(formula(np.array([h]))[0]) <= NEGLIGIBLE_FACTOR * (1 + 1e-9)


def test_a_kernel_horizon_is_its_longest_term_and_infinite_with_a_static_part():
    evolving = SpaceTime(Incompressible(), TimeSE(6 * HOUR))
    tide = SpaceTime(Incompressible(300e3, 1e-3), Oscillation(12.42 * HOUR, 2 * DAY), label="M2")
    assert Sum((evolving, tide)).horizon_s == max(evolving.horizon_s, tide.horizon_s) == tide.horizon_s
    assert Sum((Incompressible(label="steady"), evolving)).horizon_s == math.inf
    assert Incompressible().horizon_s == math.inf


def _long_record(kernel, n=150, span_s=40 * DAY, seed=5):
    """A GP grown one drift at a time over `span_s`, and the observations it holds."""
    rng = np.random.default_rng(seed)
    gp = FunctionalGP(kernel, DriftNoise(2e-3, 0.02, 0.01))
    for t in np.sort(rng.uniform(0, span_s, size=n)):
        nodes = np.column_stack([rng.uniform(-20e3, 20e3, size=(3, 2)), t + np.array([0.0, 1.5, 3.0]) * HOUR])
        weights = rng.uniform(500, 3000, size=3)
        gp.add(nodes, weights, rng.normal(0, 300, size=2), fixed_var_m2=(50.0, 50.0), features=(weights.sum(), 0.0, 0.0, 0.0))
    return gp


KERNEL = Sum((SpaceTime(Incompressible(20e3, 0.05), TimeSE(6 * HOUR)),
              SpaceTime(Incompressible(250e3, 0.01, label="tide"), Oscillation(12.42 * HOUR, 1.5 * DAY), label="M2")))


def test_observations_beyond_the_horizon_are_skipped_and_nothing_changes():
    gp = _long_record(KERNEL)
    # the same observations factorised at once from the whole Gram matrix
    whole = gp.with_hyperparameters(gp.kernel, gp.noise)
    np.testing.assert_allclose(gp.factor, whole.factor, rtol=1e-9, atol=1e-9 * np.abs(whole.factor).max())

    t_end = gp.latest_time_s
    pts = np.column_stack([np.linspace(-8e3, 8e3, 30), np.linspace(3e3, -4e3, 30), t_end + np.linspace(0, 6 * HOUR, 30)])
    first = gp.first_correlated(pts[:, 2])
    assert 0 < first < gp.n_obs - 5   # most of the record is out of reach, the recent part is not
    full = gp.cross(pts)
    assert np.all(full[:, :2 * first] == 0.0)
    np.testing.assert_array_equal(gp.cross(pts, start=first), full[:, 2 * first:])

    # the trailing solve gives what the whole one gives, for covariances vanishing before `first`
    a = np.random.default_rng(1).normal(size=(2, full.shape[0]))
    b = full.T @ a.T
    want = full @ np.linalg.solve(whole.gram(), b)
    got = full[:, 2 * first:] @ gp.solve(b[2 * first:], first)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10 * np.abs(want).max())

    # predictions against dense conditioning on every observation
    mean, cov = gp.predict(pts)
    gram = whole.gram()
    want_mean = full @ np.linalg.solve(gram, gp.values.reshape(-1))
    np.testing.assert_allclose(mean.reshape(-1), want_mean, rtol=1e-8, atol=1e-12)
    want_cov = KERNEL.cov(pts, pts).transpose(0, 2, 1, 3).reshape(60, 60) - full @ np.linalg.solve(gram, full.T)
    for q in range(len(pts)):
        np.testing.assert_allclose(cov[q], want_cov[2 * q:2 * q + 2, 2 * q:2 * q + 2], rtol=1e-7, atol=1e-12)


def test_far_future_points_see_only_the_prior():
    gp = _long_record(KERNEL, n=40, span_s=5 * DAY)
    far = np.array([[0.0, 0.0, gp.latest_time_s + 2 * KERNEL.horizon_s]])
    assert gp.first_correlated(far[:, 2]) == gp.n_obs
    mean, cov = gp.predict(far)
    assert np.all(mean == 0.0)
    np.testing.assert_array_equal(cov, KERNEL.diag(far))


def test_the_estimator_with_a_short_coherence_time_matches_a_from_scratch_factorisation():
    """A month of dives with a 3 h coherence time: the per-surfacing updates (which skip the
    past beyond the horizon) end at the factor and estimate a from-scratch factorisation gives."""
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    cycles = run_route(flow, np.roll(route, -1, axis=0), route[0], 40, VehicleConfig(gps_std_m=10.0), seed=3)
    est = CurrentEstimator(time_model="se", tau_s=3 * HOUR, learn_every=0)
    for sc in cycles:
        est.add_cycle(sc.cycle)
    gp = est.gp_
    t_end = est.latest_time_s_
    assert gp.first_correlated([t_end]) > gp.n_obs // 2
    whole = gp.with_hyperparameters(gp.kernel, gp.noise)
    pts = np.column_stack([np.linspace(-10e3, 10e3, 12), np.zeros(12), np.full(12, t_end)])
    np.testing.assert_allclose(gp.predict(pts)[0], whole.predict(pts)[0], rtol=1e-7, atol=1e-9)
