"""FunctionalGP against brute-force dense Gaussian conditioning."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from agent.estimation.gp import DIRECT, DRIFT, FunctionalGP, cholesky
from agent.estimation.noise import DriftNoise
from agent.estimation.kernels import Incompressible, Standard

KERNEL = Incompressible(15e3, 0.1)
NOISE = DriftNoise(2e-3, 0.02, 0.01)


def random_observations(rng, n=5):
    obs = []
    for k in range(n):
        m = rng.integers(1, 6)
        nodes = rng.uniform(-30e3, 30e3, size=(m, 2))
        weights = rng.uniform(100, 3000, size=m)
        value = rng.normal(0, 500, size=2)
        obs.append((nodes, weights, value, k % 2 == 0))
    return obs


def features(weights):
    """A drift's noise features (duration, distance, surface time, forecast std) for a test dive."""
    return np.array([weights.sum(), 0.4 * weights.sum(), 0.05 * weights.sum(), 300.0])


def build(obs, kernel=KERNEL, noise=NOISE):
    gp = FunctionalGP(kernel, noise)
    for nodes, weights, value, is_drift in obs:
        if is_drift:
            gp.add(nodes, weights, value, kind=DRIFT, fixed_var_m2=(50.0, 50.0), features=features(weights))
        else:
            gp.add(nodes, weights, value, kind=DIRECT, fixed_var_m2=(20.0, 30.0))
    return gp


def dense_joint(obs, points, kernel=KERNEL, noise=NOISE):
    """Brute force: covariance of every functional and every point, one pair of nodes at a time."""

    def k(a, b):
        return kernel.cov(np.asarray(a)[None], np.asarray(b)[None])[0, 0]

    n, p = len(obs), len(points)
    koo = np.zeros((2 * n, 2 * n))
    kxo = np.zeros((2 * p, 2 * n))
    for i, (ni, wi, vi, _) in enumerate(obs):
        for j, (nj, wj, _, _) in enumerate(obs):
            koo[2 * i:2 * i + 2, 2 * j:2 * j + 2] = sum(wa * wb * k(a, b) for a, wa in zip(ni, wi) for b, wb in zip(nj, wj))
        for q, x in enumerate(points):
            kxo[2 * q:2 * q + 2, 2 * i:2 * i + 2] = sum(wa * k(x, a) for a, wa in zip(ni, wi))
    r = []
    for nodes, weights, value, is_drift in obs:
        if is_drift:
            duration, distance, surface, forecast_std = features(weights)
            r += [50.0 + (NOISE.rate_mps * duration) ** 2 + (NOISE.rel * np.hypot(*value)) ** 2
                  + (NOISE.distance_rel * distance) ** 2 + (NOISE.surface_mps * surface) ** 2
                  + (NOISE.unknown * forecast_std) ** 2] * 2
        else:
            r += [20.0, 30.0]
    kxx = np.block([[k(a, b) for b in points] for a in points])
    return koo + np.diag(r), kxo, kxx


def test_posterior_matches_dense_solve():
    rng = np.random.default_rng(0)
    obs = random_observations(rng)
    points = rng.uniform(-30e3, 30e3, size=(4, 2))
    gp = build(obs)
    koo, kxo, kxx = dense_joint(obs, points)
    z = np.concatenate([o[2] for o in obs])
    mean_ref = kxo @ np.linalg.solve(koo, z)
    cov_ref = kxx - kxo @ np.linalg.solve(koo, kxo.T)
    mean, cov = gp.predict(points)
    np.testing.assert_allclose(mean.reshape(-1), mean_ref, rtol=1e-8, atol=1e-12)
    for q in range(len(points)):
        np.testing.assert_allclose(cov[q], cov_ref[2 * q:2 * q + 2, 2 * q:2 * q + 2], rtol=1e-7, atol=1e-12)


def test_appended_factor_equals_fresh_factorisation_and_refactor_is_consistent():
    rng = np.random.default_rng(1)
    gp = build(random_observations(rng, 7))
    np.testing.assert_allclose(gp.factor @ gp.factor.T, gp.gram(), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(gp.factor, np.linalg.cholesky(gp.gram()), rtol=1e-8, atol=1e-9)
    pts = rng.uniform(-10e3, 10e3, size=(3, 2))
    before = gp.predict(pts)[0]
    other = gp.with_hyperparameters(Standard(25e3, 0.2), NOISE)
    assert np.abs(other.predict(pts)[0] - before).max() > 1e-6
    np.testing.assert_allclose(gp.predict(pts)[0], before, rtol=0)  # the original is untouched
    np.testing.assert_allclose(other.with_hyperparameters(KERNEL, NOISE).predict(pts)[0], before, rtol=1e-9)


def test_log_marginal_likelihood_matches_scipy():
    rng = np.random.default_rng(2)
    obs = random_observations(rng, 6)
    gp = build(obs)
    koo, _, _ = dense_joint(obs, np.zeros((1, 2)))
    z = np.concatenate([o[2] for o in obs])
    expected = multivariate_normal(np.zeros(len(z)), koo).logpdf(z)
    assert gp.log_marginal_likelihood() == pytest.approx(expected, rel=1e-10)
    sub = gp.subset(slice(2, None))
    koo_sub, _, _ = dense_joint(obs[2:], np.zeros((1, 2)))
    assert sub.log_marginal_likelihood() == pytest.approx(multivariate_normal(np.zeros(len(z) - 4), koo_sub).logpdf(z[4:]), rel=1e-10)


def test_streamfunction_mean_is_consistent_with_the_velocity_mean():
    rng = np.random.default_rng(3)
    gp = build(random_observations(rng, 5))
    pts = rng.uniform(-20e3, 20e3, size=(6, 2))
    h = 1.0
    dpsi_dn = (gp.stream_mean(pts + [0, h]) - gp.stream_mean(pts - [0, h])) / (2 * h)
    dpsi_de = (gp.stream_mean(pts + [h, 0]) - gp.stream_mean(pts - [h, 0])) / (2 * h)
    mean = gp.predict(pts)[0]
    np.testing.assert_allclose(np.column_stack([dpsi_dn, -dpsi_de]), mean, rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="no streamfunction"):
        FunctionalGP(Standard()).stream_mean(pts)


def test_cholesky_adds_jitter_only_when_needed():
    a = np.ones((3, 3))  # rank one: fails without jitter
    chol = cholesky(a)
    assert np.allclose(chol @ chol.T, a, atol=1e-3)
    good = np.array([[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_array_equal(cholesky(good), np.linalg.cholesky(good))
    with pytest.raises(np.linalg.LinAlgError):
        cholesky(-np.eye(2))


def test_bad_observation_is_refused():
    gp = FunctionalGP(KERNEL)
    with pytest.raises(ValueError, match="non-finite"):
        gp.add([[0.0, np.nan]], [1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="matching nodes and weights"):
        gp.add([[0.0, 0.0]], [1.0, 2.0], [0.0, 0.0])
    assert gp.n_obs == 0
