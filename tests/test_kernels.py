"""Kernels against finite differences of the scalar squared exponential, and their structure."""

import numpy as np
import pytest

from agent.estimation.gp import FunctionalGP
from agent.estimation.noise import DriftNoise
from agent.estimation.kernels import CurlFree, Helmholtz, Incompressible, Standard, as_matrix, make_kernel
from tests.support.finite_differences import divergence_fd, vorticity_fd

L, VAR = 20e3, 0.3


def scalar_k(d, length_m=L, var=VAR):
    """The streamfunction / potential prior k(d) = s^2 exp(-|d|^2/2l^2), with s^2 = var l^2."""
    return var * length_m**2 * np.exp(-0.5 * (d[0] ** 2 + d[1] ** 2) / length_m**2)


def hessian_fd(f, d, h=5.0):
    """Central-difference Hessian of a scalar function of a 2-vector."""
    out = np.empty((2, 2))
    for i in range(2):
        for j in range(2):
            ei, ej = np.eye(2)[i] * h, np.eye(2)[j] * h
            out[i, j] = (f(d + ei + ej) - f(d + ei - ej) - f(d - ei + ej) + f(d - ei - ej)) / (4 * h * h)
    return out


OFFSETS = [np.array(v) for v in ([0.0, 0.0], [5e3, -3e3], [-12e3, 20e3], [30e3, 1e3])]


@pytest.mark.parametrize("d", OFFSETS)
def test_incompressible_is_the_rotated_hessian_of_the_streamfunction_kernel(d):
    # w = (dphi/dy, -dphi/dx): Cov(w_i(x), w_j(x')) = -R H R^T with H the Hessian of k in d.
    h = hessian_fd(scalar_k, d)
    rot = np.array([[0.0, 1.0], [-1.0, 0.0]])
    expected = -rot @ h @ rot.T
    got = Incompressible(L, VAR).cov(d[None], np.zeros((1, 2)))[0, 0]
    np.testing.assert_allclose(got, expected, atol=1e-6 * VAR)


@pytest.mark.parametrize("d", OFFSETS)
def test_curl_free_is_minus_the_hessian_of_the_potential_kernel(d):
    expected = -hessian_fd(scalar_k, d)
    got = CurlFree(L, VAR).cov(d[None], np.zeros((1, 2)))[0, 0]
    np.testing.assert_allclose(got, expected, atol=1e-6 * VAR)


def test_standard_is_diagonal_squared_exponential():
    d = np.array([[7e3, -4e3]])
    got = Standard(L, VAR).cov(d, np.zeros((1, 2)))[0, 0]
    np.testing.assert_allclose(got, np.eye(2) * scalar_k(d[0]) / L**2)


def test_incompressible_stream_cov_is_the_derivative_of_the_scalar_kernel():
    # Cov(phi(x), w_e(x')) = d k/d y', Cov(phi(x), w_n(x')) = -d k/d x' (finite differences in x').
    x, xp, h = np.array([3e3, -2e3]), np.array([-8e3, 5e3]), 1.0
    k = lambda b: scalar_k(x - b)
    dk_dy = (k(xp + [0, h]) - k(xp - [0, h])) / (2 * h)
    dk_dx = (k(xp + [h, 0]) - k(xp - [h, 0])) / (2 * h)
    got = Incompressible(L, VAR).stream_cov(x[None], xp[None])[0, 0]
    np.testing.assert_allclose(got, [dk_dy, -dk_dx], rtol=1e-6)


@pytest.mark.parametrize("kernel", [Incompressible(L, VAR), Standard(L, VAR), CurlFree(L, VAR), Helmholtz(L, VAR, 8e3, 0.05)])
def test_gram_matrices_are_symmetric_positive_semidefinite(kernel):
    rng = np.random.default_rng(3)
    pts = rng.uniform(-40e3, 40e3, size=(60, 2))
    k = as_matrix(kernel.cov(pts, pts))
    np.testing.assert_allclose(k, k.T, atol=1e-14)
    assert np.linalg.eigvalsh(k).min() > -1e-9 * np.abs(k).max()
    # the cross block is the transpose of its mirror
    other = rng.uniform(-40e3, 40e3, size=(7, 2))
    np.testing.assert_allclose(as_matrix(kernel.cov(pts, other)), as_matrix(kernel.cov(other, pts)).T, atol=1e-14)


def test_incompressible_posterior_mean_is_divergence_free_and_standard_is_not():
    rng = np.random.default_rng(7)
    obs_pts = rng.uniform(-20e3, 20e3, size=(12, 2))
    obs_w = rng.normal(0, 0.3, size=(12, 2))
    grid = rng.uniform(-15e3, 15e3, size=(40, 2))
    ratios = {}
    for name in ("incompressible", "standard"):
        gp = FunctionalGP(make_kernel(name, 10e3, 0.2))
        for p, w in zip(obs_pts, obs_w):
            gp.add(p[None], [1.0], w, kind=1, fixed_var_m2=(1e-4, 1e-4))
        f = lambda x: gp.predict(x)[0]
        ratios[name] = np.abs(divergence_fd(f, grid)).mean() / np.abs(vorticity_fd(f, grid)).mean()
    assert ratios["incompressible"] < 1e-6
    assert ratios["standard"] > 0.1


def test_one_helmholtz_constructor():
    # the estimator's "helmholtz" is `Helmholtz`: the curl-free part at the same length scale and a
    # tenth of the variance unless given, `fixed` held in both parts
    assert make_kernel("helmholtz", 20e3, 0.3, fixed=("length_m",)) == Helmholtz(20e3, 0.3, fixed=("length_m",))
    curl = Helmholtz(20e3, 0.3).terms[1]
    assert (curl.length_m, curl.var_mps2) == (20e3, pytest.approx(0.03))
    assert Helmholtz(20e3, 0.3, fixed=("length_m",)).n_params == 2


def test_theta_round_trip_and_bounds():
    k = Helmholtz(30e3, 0.4, 5e3, 0.02)
    np.testing.assert_allclose(k.with_theta(k.theta).theta, k.theta)
    assert len(k.bounds) == len(k.theta) == 4
    assert k.hyperparameters()["curl_free_length_m"] == pytest.approx(5e3)
    with pytest.raises(ValueError, match="unknown kernel 'rbf'"):
        make_kernel("rbf")


@pytest.mark.parametrize("kernel", [Incompressible(L, VAR), Standard(L, VAR), CurlFree(L, VAR), Helmholtz(L, VAR, 8e3, 0.05)])
def test_diag_is_the_covariance_of_a_point_with_itself(kernel):
    pts = np.random.default_rng(4).uniform(-40e3, 40e3, size=(9, 2))
    np.testing.assert_allclose(kernel.diag(pts), np.einsum("iiab->iab", kernel.cov(pts, pts)), rtol=1e-14)


def test_sum_is_n_ary_and_generic():
    a, b, c = Incompressible(L, VAR, label="a"), CurlFree(5e3, 0.01, label="b"), Standard(50e3, 0.2, label="c")
    total = a + b + c
    assert len(total.terms) == 3
    pts = np.random.default_rng(5).uniform(-20e3, 20e3, size=(6, 2))
    np.testing.assert_allclose(total.cov(pts, pts), a.cov(pts, pts) + b.cov(pts, pts) + c.cov(pts, pts), rtol=1e-13)
    assert set(total.hyperparameters()) == {f"{p}_{n}" for p in "abc" for n in ("length_m", "var_mps2")}
    theta = total.theta + 0.1
    again = total.with_theta(theta)
    np.testing.assert_allclose(again.theta, theta)
    assert again.terms[2].length_m == pytest.approx(50e3 * np.exp(0.1))
    with pytest.raises(ValueError, match="appears twice"):
        (Incompressible() + Standard()).hyperparameters()


def test_fixed_parameters_are_held_out_of_theta():
    k = Incompressible(L, VAR, fixed=("length_m",))
    assert k.n_params == 1 and list(k.hyperparameters()) == ["var_mps2"]
    assert k.with_theta([np.log(0.2)]).length_m == L


def test_drift_noise_uses_the_same_parameter_machinery():
    noise = DriftNoise(2e-3, 0.05, 0.1, 0.01, 0.03)
    np.testing.assert_allclose(noise.theta, np.log([2e-3, 0.05, 0.1, 0.01, 0.03]))
    assert noise.with_theta(noise.theta + np.log(2)).rel == pytest.approx(0.1)
    assert len(noise.bounds) == len(noise.prior_log_std) == 5
