"""Learning's objective: its exact gradient against central finite differences (at the start and
at the optimum, for every kernel family), and a search that does not depend on rounding."""

import numpy as np
import pytest

from agent.estimation.estimator import CurrentEstimator
from agent.estimation.noise import DriftNoise
from agent.estimation.kernels import Incompressible, Offsets, SpaceTime, Sum
from agent.estimation.time_factors import Oscillation, TimeMatern12, TimeMatern52, TimeSE
from agent.estimation.prior import build_kernel, build_noise, has_exact_gradient, learn, log_posterior
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route
from tests.support.finite_differences import gradient_fd

MODELS = {
    "static incompressible": {"kernel": "incompressible"},
    "space-time with tides and inertial": {"kernel": "incompressible", "time_model": "se",
                                           "constituents": ("M2", "K1", "inertial"), "latitude_deg": 43},
    "helmholtz, matern, steady part, speed scale": {"kernel": "helmholtz", "time_model": "matern52",
                                                    "steady_var_mps2": 0.05, "learn_speed_scale": True},
    "standard with a tide": {"kernel": "standard", "constituents": ("S2",)},
    "ornstein-uhlenbeck in time": {"kernel": "incompressible", "time_model": "matern12", "length_m": 300e3},
}


def cycles(n=10, seed=3):
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    return run_route(flow, np.roll(route, -1, axis=0), route[0], n, VehicleConfig(gps_std_m=10.0), seed=seed)


def estimator(options, n=10):
    est = CurrentEstimator(**options, learn_every=0)
    for sc in cycles(n):
        est.add_cycle(sc.cycle)
    return est


def check_gradient(est):
    gp = est.gp_
    f = log_posterior(gp, build_kernel(est.config), build_noise(est.config))
    x = np.concatenate([gp.kernel.theta, gp.noise.theta])
    value, grad = f(x)
    assert grad is not None and np.all(np.isfinite(grad))
    assert value == pytest.approx(f(x, with_grad=False)[0], rel=1e-12)
    fd = gradient_fd(lambda y: f(y, with_grad=False)[0], x)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * max(1.0, float(np.max(np.abs(fd)))))
    return grad


@pytest.mark.parametrize("name", list(MODELS))
def test_gradient_matches_central_differences_at_the_start_and_at_the_optimum(name):
    est = estimator(MODELS[name])
    assert has_exact_gradient(est.gp_.kernel, est.gp_.noise)
    start = check_gradient(est)
    assert np.max(np.abs(start)) > 0.1   # the start is not already stationary: the check means something
    est.learn_hyperparameters()
    check_gradient(est)


def test_learned_hyperparameters_do_not_depend_on_rounding():
    # a drift changed by a nanometre changes the likelihood by rounding only: the search must end
    # at the same hyperparameters (a forward-difference gradient sent it 2 % away)
    runs = []
    for nudge_m in (0.0, 1e-9):
        est = CurrentEstimator(learn_every=0)
        for k, sc in enumerate(cycles(20)):
            c = sc.cycle
            if k == 5:
                c = type(c)(c.time_s, c.dr_en_m, c.fix_en_m + nudge_m, c.start_std_m, c.fix_std_m)
            est.add_cycle(c)
        runs.append(est.learn_hyperparameters())
    for key in runs[0]:
        assert runs[1][key] == pytest.approx(runs[0][key], rel=1e-5), key


def test_kernels_without_a_derivative_rule_fall_back_to_differences():
    class Mine(Incompressible):   # a subclass may change the formula: it gets no inherited rule
        pass

    class MyTide(Oscillation):
        pass

    assert Incompressible().has_gradient and not Mine().has_gradient
    assert not (SpaceTime(Incompressible(), Oscillation()) + Mine()).has_gradient
    assert SpaceTime(Incompressible(), Oscillation()).has_gradient
    assert not SpaceTime(Incompressible(), MyTide()).has_gradient
    assert not Sum((SpaceTime(Mine(), TimeSE()),)).has_gradient
    est = CurrentEstimator(learn_every=0)
    assert not has_exact_gradient(Mine(), est.gp_.noise)

    class MyNoise(DriftNoise):
        pass

    assert has_exact_gradient(Incompressible(), DriftNoise()) and not has_exact_gradient(Incompressible(), MyNoise())
    # and learning still runs, by differences, on such a kernel
    gp = estimator(MODELS["static incompressible"], n=6).gp_
    mine = Mine(gp.kernel.length_m, gp.kernel.var_mps2)
    found = learn(gp.with_hyperparameters(mine, gp.noise), mine, gp.noise)
    assert found is not None and type(found[0]) is Mine


def test_kept_offsets_give_the_same_gram_bit_for_bit():
    est = estimator(MODELS["space-time with tides and inertial"], n=6)
    gp = est.gp_
    kept = gp.keeping_offsets()
    for scale in (1.0, 0.5):   # twice: the second evaluation reads the kept offsets
        k = gp.kernel.with_theta(gp.kernel.theta + np.log(scale))
        np.testing.assert_array_equal(kept.gram(k), gp.gram(k))


def test_gradient_with_more_nodes_than_one_dense_gram_product():
    # every EM segment kept as a node: past the dense product, the Gram is built in blocks of
    # observations and the gradient's trace in blocks of node rows against the whole window
    est = CurrentEstimator(store_nodes=None, learn_every=0)
    for sc in cycles(40):
        est.add_cycle(sc.cycle)
    assert est.gp_.n_nodes > 1500
    check_gradient(est)


@pytest.mark.parametrize("kernel", [
    SpaceTime(Incompressible(20e3, 0.3), TimeSE(3 * 3600.0)),
    SpaceTime(Incompressible(20e3, 0.3), TimeMatern52(3 * 3600.0)),
    SpaceTime(Incompressible(20e3, 0.3), TimeMatern12(3 * 3600.0)),
    SpaceTime(Incompressible(20e3, 0.3), Oscillation(12.42 * 3600.0, 2 * 86400.0)),
    Sum((SpaceTime(Incompressible(300e3, 1e-3, fixed=("length_m",)), Oscillation(12.42 * 3600.0, fixed=("tau_s",)),
                   label="M2"),
         SpaceTime(Incompressible(300e3, 2e-3, fixed=("length_m",)), Oscillation(23.93 * 3600.0, fixed=("tau_s",)),
                   label="K1"))),
], ids=["se", "matern52", "matern12", "oscillation", "grouped amplitudes"])
def test_each_kernel_block_derivative_matches_central_differences(kernel):
    # every block's derivative in each log-parameter, against differences of the kernel itself
    rng = np.random.default_rng(2)
    a = np.column_stack([rng.uniform(-30e3, 30e3, (7, 2)), rng.uniform(0, 86400.0, 7)])
    b = np.column_stack([rng.uniform(-30e3, 30e3, (5, 2)), rng.uniform(0, 86400.0, 5)])
    assert kernel.has_gradient
    grads = list(kernel.parts_grads(Offsets(a, b)))
    assert len(grads) == kernel.n_params
    theta = kernel.theta
    for i, got in enumerate(grads):
        for part in range(3):
            fd = gradient_fd(lambda y: kernel.with_theta(theta[:i].tolist() + [y[0]] + theta[i + 1:].tolist())
                             .parts(a, b)[part].sum(), theta[i:i + 1], h=1e-5)[0]
            assert float(got[part].sum()) == pytest.approx(fd, rel=1e-6, abs=1e-12)
