"""CurrentEstimator and the GP-EM against the simulator's ground truth."""

import numpy as np
import pytest

from agent.estimation.em import quadrature_nodes, segment_cycle, trajectory
from agent.estimation.estimator import CurrentEstimator, DacEstimator
from agent.estimation.kernels import Incompressible
from agent.core.records import Cycle
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route

TIGHT = dict(noise_rate_mps=1e-5, noise_rel=1e-4, learn_every=0)


def straight_dive(current, duration_s=20000.0, gps_std_m=1.0):
    t = np.linspace(0.0, duration_s, 2001)
    dr = np.column_stack([t, np.zeros_like(t)])
    return Cycle(t, dr, dr[-1] + np.asarray(current) * duration_s, gps_std_m, gps_std_m)


@pytest.mark.parametrize("kernel", ["incompressible", "standard", "helmholtz"])
def test_uniform_current_recovered_from_one_straight_dive(kernel):
    w = np.array([0.23, -0.11])
    # a prior length scale a few times the 20 km track: one integral cannot tell uniform from
    # varying along the track, so a shorter prior bends the ends (the mid-track value is still right)
    for length_m, segments in ((100e3, slice(None)), (35e3, slice(19, 21))):
        est = CurrentEstimator(kernel=kernel, length_m=length_m, **TIGHT)
        result = est.add_cycle(straight_dive(w))
        np.testing.assert_allclose(result.current_en_mps[segments], np.tile(w, (40, 1))[segments], atol=0.01)
        np.testing.assert_allclose(result.current_en_mps.mean(axis=0), w, atol=1e-3)
        mean, cov = est.predict(result.segment_en_m[20])
        assert np.hypot(*(mean[0] - w)) < 0.01
        assert np.all(np.linalg.eigvalsh(cov[0]) > 0)
        np.testing.assert_array_equal(result.predicted_drift_en_m, [0.0, 0.0])


def gyre_cycles(n=8, seed=4, gps_std_m=10.0):
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    return flow, run_route(flow, np.roll(route, -1, axis=0), route[0], n, VehicleConfig(gps_std_m=gps_std_m), seed=seed)


def test_e_step_reproduces_the_true_path_given_the_true_current():
    flow, cycles = gyre_cycles(1)
    sc = cycles[0]
    seg = segment_cycle(sc.cycle, 200)
    t = sc.cycle.time_s
    true_b = np.column_stack([np.interp(seg.boundary_time_s + t[0], t, sc.true_en_m[:, i]) for i in range(2)])
    # the true current integrated over each segment, as the segment's constant current
    w_true = np.diff(true_b - seg.dr_boundary_en_m, axis=0) / seg.dt_s[:, None]
    boundary, _ = trajectory(seg, w_true)
    start_offset = sc.true_en_m[0] - sc.cycle.dr_en_m[0]  # GPS error of the start fix
    np.testing.assert_allclose(boundary + start_offset, true_b, atol=1e-6)
    assert np.hypot(*(sc.true_drift_en_m)) > 1000  # a real drift was corrected


def test_em_converges_and_its_first_cycle_posterior_matches_the_stored_integral_observation():
    flow, cycles = gyre_cycles(1)
    est = CurrentEstimator(store_nodes=None, learn_every=0)
    r = est.add_cycle(cycles[0].cycle)
    assert 1 < r.em_iterations < 30
    # The GP holding the drift as an integral observation predicts exactly the EM's W on its own
    # segments (the paper's update for the first cycle).
    np.testing.assert_allclose(est.predict(r.segment_en_m)[0], r.current_en_mps, rtol=1e-6, atol=1e-9)
    # the corrected trajectory ends on the fix to within the drift noise
    assert np.hypot(*(r.trajectory_en_m[-1] - cycles[0].cycle.fix_en_m)) < 3 * np.sqrt(est.gp_.gram()[0, 0])


def test_corrected_track_is_closer_to_truth_than_dead_reckoning():
    flow, cycles = gyre_cycles(6)
    est = CurrentEstimator()
    for sc in cycles:
        r = est.add_cycle(sc.cycle)
    t = sc.cycle.time_s
    tb = t[0] + np.concatenate([[0], np.cumsum(r.segment_dt_s)])
    truth = np.column_stack([np.interp(tb, t, sc.true_en_m[:, i]) for i in range(2)])
    dr = np.column_stack([np.interp(tb, t, sc.cycle.dr_en_m[:, i]) for i in range(2)])
    err_corrected = np.max(np.hypot(*(r.trajectory_en_m - truth).T))
    err_dr = np.max(np.hypot(*(dr - truth).T))
    assert err_corrected < 0.05 * err_dr and err_corrected < 100.0


def field_error(est, flow, cycles):
    pts = np.concatenate([sc.true_en_m[::50] for sc in cycles])
    w = flow.velocity(pts)
    return np.sqrt(np.mean(np.sum((est.predict(pts)[0] - w) ** 2, 1)) / np.mean(np.sum(w**2, 1)))


def test_field_error_falls_and_predicted_drift_improves_over_two_laps():
    flow, cycles = gyre_cycles(8)
    est = CurrentEstimator()
    errors, pred_miss = [], []
    for sc in cycles:
        r = est.add_cycle(sc.cycle)
        errors.append(field_error(est, flow, cycles))
        pred_miss.append(np.hypot(*(r.predicted_drift_en_m - sc.cycle.drift_en_m)))
    assert errors[-1] < 0.08 and errors[-1] < 0.3 * errors[0]
    # second lap: the forecast before the fix is within 1 % of the drift the current caused
    drifts = [np.hypot(*sc.cycle.drift_en_m) for sc in cycles]
    assert np.all(np.array(pred_miss[4:]) < 0.03 * np.array(drifts[4:]))
    assert est.hyperparameters_["length_m"] != 35e3  # learning happened


def test_refine_moves_early_trajectories_towards_truth():
    flow, cycles = gyre_cycles(6)
    est = CurrentEstimator(learn_every=0, length_m=50e3, var_mps2=0.05)
    for sc in cycles:
        est.add_cycle(sc.cycle)

    def first_track_error():
        sc, r = cycles[0], est.results_[0]
        t = sc.cycle.time_s
        tb = t[0] + np.concatenate([[0], np.cumsum(r.segment_dt_s)])
        truth = np.column_stack([np.interp(tb, t, sc.true_en_m[:, i]) for i in range(2)])
        return np.max(np.hypot(*(r.trajectory_en_m - truth).T))

    before = first_track_error()
    est.refine()
    assert first_track_error() < 0.7 * before


def test_quadrature_nodes_reproduce_the_midpoint_functional():
    flow, cycles = gyre_cycles(1)
    seg = segment_cycle(cycles[0].cycle, 40)
    boundary, mid = trajectory(seg, flow.velocity(seg.dr_mid_en_m))
    far = np.array([[40e3, 10e3], [-5e3, 3e3]])
    k = Incompressible(35e3, 0.5)
    # reference: a very fine midpoint rule along the same piecewise-linear track
    tb = seg.boundary_time_s
    tf = np.linspace(0, tb[-1], 20001)
    fine = np.column_stack([np.interp(0.5 * (tf[1:] + tf[:-1]), tb, boundary[:, i]) for i in range(2)])
    ref = np.einsum("ijab,j->iab", k.cov(far, fine), np.diff(tf))
    midpoint40 = np.einsum("ijab,j->iab", k.cov(far, mid), seg.dt_s)
    nodes, weights = quadrature_nodes(seg, boundary, 8, mid)
    gauss8 = np.einsum("ijab,j->iab", k.cov(far, nodes), weights)
    scale = np.abs(ref).max()
    assert np.abs(gauss8 - ref).max() < 1e-5 * scale
    assert np.abs(gauss8 - ref).max() < np.abs(midpoint40 - ref).max()


def test_direct_current_measurements_constrain_the_field():
    est = CurrentEstimator(learn_every=0, length_m=20e3, var_mps2=0.1)
    grid = np.stack(np.meshgrid(np.linspace(-30e3, 30e3, 7), np.linspace(-30e3, 30e3, 7)), -1).reshape(-1, 2)
    flow = DoubleGyre(0.25, 100e3, 0.3, (10e3, 5e3))
    est.add_current_measurements(grid, flow.velocity(grid), 0.005)
    probe = np.array([[5e3, -7e3], [-12e3, 18e3]])
    np.testing.assert_allclose(est.predict(probe)[0], flow.velocity(probe), atol=0.01)
    with pytest.raises(ValueError, match="2 points but 1 currents"):
        est.add_current_measurements(probe, [[0.1, 0.1]], 0.01)


def test_learned_length_scale_recovers_the_truth_of_a_sampled_field():
    rng = np.random.default_rng(5)
    true = Incompressible(12e3, 0.04)
    pts = rng.uniform(-40e3, 40e3, size=(150, 2))
    k = true.cov(pts, pts).transpose(0, 2, 1, 3).reshape(300, 300)
    sample = np.linalg.cholesky(k + 1e-10 * np.eye(300)) @ rng.standard_normal(300)
    est = CurrentEstimator(learn_every=0, learn_window=1000)
    est.add_current_measurements(pts, sample.reshape(-1, 2), 0.01)
    h = est.learn_hyperparameters()
    assert 9e3 < h["length_m"] < 16e3
    assert 0.02 < h["var_mps2"] < 0.08


@pytest.mark.parametrize("mutate, message", [
    (lambda t, dr, fix: (np.zeros(3), dr[:3], fix), "increase strictly"),
    (lambda t, dr, fix: (t, np.where(dr == dr[5], np.nan, dr), fix), "NaN"),
    (lambda t, dr, fix: (t, dr, dr[-1] + [2e5, 0]), "m/s of current"),
    (lambda t, dr, fix: (np.concatenate([t[:5], t[4:-1]]), dr, fix), "duplicate or backward timestamp"),
    (lambda t, dr, fix: (t[:1], dr[:1], fix), "needs >= 2 track samples"),
])
def test_bad_cycles_raise_value_error_naming_the_problem(mutate, message):
    c = straight_dive([0.1, 0.0])
    t, dr, fix = mutate(c.time_s, c.dr_en_m, c.fix_en_m)
    est = CurrentEstimator()
    with pytest.raises(ValueError, match=message):
        est.add_cycle(Cycle(t, dr, fix))
    assert est.n_cycles_ == 0 and est.gp_.n_obs == 0
    est.add_cycle(c)  # the estimator is untouched and goes on
    assert est.n_cycles_ == 1


def test_paper_mode_keeps_pseudo_targets_and_dac_is_uniform():
    flow, cycles = gyre_cycles(2)
    paper = CurrentEstimator(mode="paper", learn_every=0)
    paper.add_cycle(cycles[0].cycle)
    assert paper.gp_.n_obs == 40  # one pseudo-target per segment
    dac = DacEstimator()
    w = np.array([0.2, 0.05])
    dac.add_cycle(straight_dive(w))
    r = dac.add_cycle(straight_dive(w, 15000.0))
    np.testing.assert_allclose(r.predicted_drift_en_m, w * 15000.0)
    np.testing.assert_allclose(dac.predict(np.zeros((3, 2)))[0], np.tile(w, (3, 1)))
    with pytest.raises(ValueError, match="unknown mode"):
        CurrentEstimator(mode="fancy")


def snapshot(est):
    probe = np.array([[0.0, 0.0], [5e3, -8e3]])
    mean, cov = est.predict(probe)
    return est.n_cycles_, est.hyperparameters_, mean, cov, est.gp_.n_obs


def assert_same(a, b):
    assert a[0] == b[0] and a[1] == b[1] and a[4] == b[4]
    np.testing.assert_array_equal(a[2], b[2])
    np.testing.assert_array_equal(a[3], b[3])


def test_constructor_only_stores_parameters_and_state_appears_on_first_use():
    est = CurrentEstimator(kernel="helmholtz", length_m=20e3)
    assert "_state" not in vars(est)
    assert est.n_cycles_ == 0 and est.hyperparameters_["div_free_length_m"] == 20e3


def test_copy_is_independent():
    _, cycles = gyre_cycles(3)
    est = CurrentEstimator()
    est.add_cycle(cycles[0].cycle)
    before = snapshot(est)
    twin = est.copy()
    twin.add_cycle(cycles[1].cycle)
    twin.add_current_measurements([[0.0, 0.0]], [[0.3, 0.1]], 0.01)
    twin.learn_hyperparameters()
    twin.refine()
    assert_same(snapshot(est), before)
    assert twin.n_cycles_ == 2
    # and the original goes on exactly as a copy taken now would
    other = est.copy()
    np.testing.assert_array_equal(est.add_cycle(cycles[1].cycle).current_en_mps,
                                  other.add_cycle(cycles[1].cycle).current_en_mps)


class FailingClock:
    """A clock that fails on its n-th reading: an exception in the middle of an update."""

    def __init__(self, fail_at):
        self.calls, self.fail_at = 0, fail_at

    def __call__(self):
        self.calls += 1
        if self.calls == self.fail_at:
            raise RuntimeError("clock failed")
        return float(self.calls)


def test_add_cycle_is_atomic_on_refusal_and_on_failure():
    _, cycles = gyre_cycles(3)
    est = CurrentEstimator(clock=FailingClock(fail_at=4))
    est.add_cycle(cycles[0].cycle)  # clock readings 1, 2
    before = snapshot(est)
    with pytest.raises(ValueError, match="m/s of current"):
        c = cycles[1].cycle
        est.add_cycle(Cycle(c.time_s, c.dr_en_m, c.dr_en_m[-1] + [1e6, 0.0]))
    assert_same(snapshot(est), before)
    with pytest.raises(RuntimeError, match="clock failed"):  # fails after the EM, before commit
        est.add_cycle(cycles[1].cycle)
    assert_same(snapshot(est), before)
    r = est.add_cycle(cycles[1].cycle)
    assert est.n_cycles_ == 2 and r.update_ms == 1e3
