"""The scalable form of the estimator against the exact GP on the same simulated dives."""

import math

import numpy as np
import pytest

from agent.core.records import Cycle
from agent.estimation.basis import split_kernel
from agent.estimation.em import segment_cycle
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.gp import FunctionalGP
from agent.estimation.kernels import Incompressible, SpaceTime, Sum
from agent.estimation.noise import DriftNoise
from agent.estimation.scalable import ScalableGP
from agent.estimation.time_factors import Oscillation, TimeSE
from sim.flows import DoubleGyre
from sim.unsteady import TidalEllipse, WithTide
from sim.vehicle import VehicleConfig, run_route, square_route

HOUR, DAY = 3600.0, 86400.0
TIDAL = dict(time_model="se", constituents=("M2", "S2", "K1", "O1", "inertial"), latitude_deg=43.0)


def dives(n, flow=None, seed=1, side_m=25e3):
    flow = flow or DoubleGyre(0.25, 100e3, 0.4, (15e3, -10e3))
    route = square_route(side_m)
    return run_route(flow, np.roll(route, -1, axis=0), route[0], n, VehicleConfig(), seed=seed)


def normalized(a, b) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1)) / np.mean(np.sum(b**2, axis=-1))))


def grid_at(t, half_m=20e3, n=9):
    e, nn = np.meshgrid(np.linspace(-half_m, half_m, n), np.linspace(-half_m, half_m, n))
    return np.column_stack([e.ravel(), nn.ravel(), np.full(e.size, t)])


def test_the_kernel_splits_into_what_the_basis_holds_and_the_rest():
    evolving = SpaceTime(Incompressible(30e3, 0.1), TimeSE(2 * DAY))
    tide = SpaceTime(Incompressible(300e3, 1e-4), Oscillation(12.42 * HOUR, 10 * DAY), label="M2")
    steady = Incompressible(30e3, 0.2, label="steady")
    long, short = split_kernel(Sum((Sum((steady, evolving)), tide)))
    assert long == (steady, tide) and short == evolving
    assert split_kernel(steady) == ((steady,), None)
    assert split_kernel(evolving) == ((), evolving)


def add_random_dives(gps, rng, n=120, span_s=50 * DAY):
    times = np.sort(rng.uniform(0, span_s, n))
    for t in times:
        nodes = np.column_stack([rng.uniform(-20e3, 20e3, (4, 2)), t + np.array([0.0, 1.0, 2.0, 3.0]) * HOUR])
        args = (nodes, rng.uniform(500, 3000, 4), rng.normal(0, 300, 2))
        kw = dict(fixed_var_m2=(50.0, 50.0), features=(1e4, 3e3, 0.0, 0.0), design=rng.normal(0, 3e3, (2, 2)))
        for gp in gps:
            gp.add(*args, **kw)
    return times


def test_an_oscillator_whose_amplitude_lasts_is_the_exact_gps_oscillation_with_an_endless_envelope():
    """The basis's rotating oscillator (phi(x) (a cos wt + b sin wt)) beside a space-time field,
    its amplitude's decorrelation time far beyond the record: the exact GP says the same."""
    def kernel(tau_s):
        return Sum((SpaceTime(Incompressible(25e3, 0.05), TimeSE(12 * HOUR)),
                    SpaceTime(Incompressible(300e3, 2e-3), Oscillation(12.42 * HOUR, tau_s), label="M2")))
    rng = np.random.default_rng(5)
    noise = DriftNoise(2e-3, 0.02, 0.01)
    exact = FunctionalGP(kernel(1e5 * DAY), noise, linear_var=(0.09, 0.01))
    scal = ScalableGP(kernel(1e5 * DAY), noise, linear_var=(0.09, 0.01))
    add_random_dives((exact, scal), rng)
    assert scal.basis_size == 4 * 2 * 4          # a, b and their rates, 2 components, at 2 x 2 points
    pts = grid_at(exact.latest_time_s, n=5)
    (m1, c1), (m2, c2) = exact.predict(pts), scal.predict(pts)
    np.testing.assert_allclose(m2, m1, rtol=1e-3, atol=1e-4 * np.abs(m1).max())
    np.testing.assert_allclose(c2, c1, rtol=1e-3, atol=1e-4 * np.abs(c1).max())
    for x, y in zip(exact.linear_posterior(), scal.linear_posterior()):
        np.testing.assert_allclose(y, x, rtol=1e-3, atol=1e-4 * np.abs(x).max())


def test_without_a_term_the_basis_holds_it_is_the_exact_gp():
    """Space-time field, a vehicle's linear unknowns: the same posterior as the exact GP, only its
    factor kept by the rows within the horizon and the unknowns in information form."""
    kernel = SpaceTime(Incompressible(25e3, 0.05), TimeSE(12 * HOUR))
    rng = np.random.default_rng(3)
    exact = FunctionalGP(kernel, DriftNoise(2e-3, 0.02, 0.01), linear_var=(0.09, 0.01))
    scal = ScalableGP(kernel, DriftNoise(2e-3, 0.02, 0.01), linear_var=(0.09, 0.01))
    times = add_random_dives((exact, scal), rng)
    assert scal.basis_size == 0
    t_end = exact.latest_time_s
    for t in (t_end, t_end - 20 * DAY):   # now, and long ago (before the kept dense window)
        pts = grid_at(t, n=5)
        (m1, c1), (m2, c2) = exact.predict(pts), scal.predict(pts)
        np.testing.assert_allclose(m2, m1, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(c2, c1, rtol=1e-6, atol=1e-10)
    for x, y in zip(exact.linear_posterior(), scal.linear_posterior()):
        np.testing.assert_allclose(y, x, rtol=1e-7, atol=1e-12)
    pts = grid_at(t_end + HOUR, n=4)
    a = rng.normal(0, 600, (2, 2 * len(pts) + 2))
    for x, y in zip(exact.moments(pts, a), scal.moments(pts, a)):
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-9 * np.abs(x).max())
    np.testing.assert_allclose(scal.stream_mean(pts), exact.stream_mean(pts), rtol=1e-7, atol=1e-6)
    # what is kept per observation does not grow with the record: rows reach back to the horizon only
    reach = kernel.horizon_s + 3 * HOUR
    within = [int(np.sum((times[:i] >= t - reach))) for i, t in enumerate(times)]
    assert all(row.shape[1] <= 2 * (k + 1) for row, k in zip(scal._rows, within))
    assert max(within) < 0.6 * len(times)


@pytest.mark.parametrize("options, flow", [
    ({}, None),
    (TIDAL, WithTide(DoubleGyre(0.25, 100e3, 0.4, (15e3, -10e3)), TidalEllipse(0.12, ("M2",), 0.4, 30.0, 0.0))),
    ({"time_model": "se", "steady_var_mps2": 0.3}, None),
], ids=["static", "tidal", "steady+evolving"])
def test_field_and_forecast_within_five_percent_of_the_exact_gp(options, flow):
    """The same 40 dives, hyperparameters learnt every 10: the scalable estimate (from the first
    dive on) against the exact one: its field on a grid at the end and its forecast RMS."""
    sims = dives(41, flow)
    exact = CurrentEstimator(learn_every=10, scalable_from=0, **options)
    scal = CurrentEstimator(learn_every=10, scalable_from=1, **options)
    err = {"exact": [], "scal": []}
    for sc in sims[:-1]:
        for name, est in (("exact", exact), ("scal", scal)):
            r = est.add_cycle(sc.cycle)
            if est.n_cycles_ > 5:
                err[name].append(float(np.hypot(*(r.predicted_drift_en_m - sc.true_drift_en_m))))
    assert isinstance(scal.gp_, ScalableGP) and isinstance(exact.gp_, FunctionalGP)
    pts = grid_at(exact.latest_time_s_)
    field_gap = normalized(scal.predict(pts[:, :2])[0], exact.predict(pts[:, :2])[0])
    rms = {k: math.sqrt(np.mean(np.square(v))) for k, v in err.items()}
    assert field_gap < 0.05, field_gap
    assert abs(rms["scal"] / rms["exact"] - 1) < 0.05, rms
    nxt = sims[-1].cycle
    (m1, c1), (m2, c2) = exact.predict_drift(nxt.time_s, nxt.dr_en_m), scal.predict_drift(nxt.time_s, nxt.dr_en_m)
    assert np.hypot(*(m1 - m2)) < 0.05 * np.hypot(*m1)
    assert abs(np.trace(c2) / np.trace(c1) - 1) < 0.1


def test_the_estimator_switches_past_its_size_and_keeps_the_estimate():
    sims = dives(40)
    exact = CurrentEstimator(learn_every=0, scalable_from=0, learn_speed_scale=True)
    switching = CurrentEstimator(learn_every=0, scalable_from=25, learn_speed_scale=True)
    for k, sc in enumerate(sims):
        exact.add_cycle(sc.cycle)
        switching.add_cycle(sc.cycle)
        assert isinstance(switching.gp_, ScalableGP) == (k + 1 >= 25)
        if k == 23:   # below the switch size the estimators are one and the same
            np.testing.assert_array_equal(switching.gp_.factor, exact.gp_.factor)
    pts = grid_at(exact.latest_time_s_)[:, :2]
    assert normalized(switching.predict(pts)[0], exact.predict(pts)[0]) < 0.01
    assert abs(switching.speed_scale_ - exact.speed_scale_) < 0.01
    switching.refine()   # batch EM works in the scalable form too
    assert isinstance(switching.gp_, ScalableGP)
    assert normalized(switching.predict(pts)[0], exact.refine().predict(pts)[0]) < 0.02


def test_a_vehicle_leaving_the_grid_lays_a_larger_one_and_the_estimate_follows_it():
    """A transect away from where it started: the grid grows with the data (a few times, not at
    every dive), and far from the first dives the field is what the exact GP says."""
    flow = DoubleGyre(0.25, 100e3, 0.4, (15e3, -10e3))
    legs = np.array([[8e3 * (k + 1), 3e3 * (-1) ** k] for k in range(30)])
    sims = run_route(flow, legs, np.zeros(2), 30, VehicleConfig(), seed=4)
    exact = CurrentEstimator(learn_every=0, scalable_from=0)
    scal = CurrentEstimator(learn_every=0, scalable_from=1)
    boxes = set()
    for sc in sims:
        exact.add_cycle(sc.cycle)
        scal.add_cycle(sc.cycle)
        boxes.add(scal.gp_._basis.box)
    assert 2 <= len(boxes) <= 12
    far = np.column_stack([np.linspace(150e3, 240e3, 10), np.zeros(10)])
    assert normalized(scal.predict(far)[0], exact.predict(far)[0]) < 0.05
    # outside every grid the estimate reverts to the prior, as the exact one does
    mean, cov = scal.predict(np.array([[2e6, 2e6]]))
    assert np.abs(mean).max() < 1e-6 and np.allclose(cov, exact.predict(np.array([[2e6, 2e6]]))[1], rtol=1e-6)


def test_two_vehicles_errors_in_the_scalable_form():
    flow = DoubleGyre(0.2, 100e3, 0.4, (15e3, -10e3))
    out = []
    for k, scale in enumerate((1.2, 0.9)):
        for sc in dives(12, flow, seed=10 + k, side_m=20e3 + 5e3 * k):
            c = sc.cycle
            dr = c.dr_en_m[0] + (c.dr_en_m - c.dr_en_m[0]) / scale   # DR's speed wrong by `scale`
            out.append(Cycle(c.time_s + 900.0 * k, dr, c.fix_en_m, 10.0, 10.0, vehicle=f"v{k}"))
    out.sort(key=lambda c: c.surface_time_s)
    exact, scal = CurrentEstimator(learn_every=0, scalable_from=0), CurrentEstimator(learn_every=0, scalable_from=1)
    for c in out:
        exact.add_cycle(c)
        scal.add_cycle(c)
    for v in ("v0", "v1"):
        a, b = exact.vehicle_errors(v), scal.vehicle_errors(v)
        assert abs(a["speed_scale"] - b["speed_scale"]) < 0.01 and abs(a["speed_scale_std"] / b["speed_scale_std"] - 1) < 0.1


def test_a_scalable_estimate_refuses_what_the_exact_one_refuses():
    sims = dives(3)
    est = CurrentEstimator(learn_every=0, scalable_from=1)
    for sc in sims[:2]:
        est.add_cycle(sc.cycle)
    before = est.predict(np.zeros((1, 2)))[0].copy()
    bad = Cycle(sims[2].cycle.time_s, sims[2].cycle.dr_en_m, sims[2].cycle.fix_en_m + 1e7)
    with pytest.raises(ValueError, match="m/s of current"):
        est.add_cycle(bad)
    np.testing.assert_array_equal(est.predict(np.zeros((1, 2)))[0], before)
    assert segment_cycle(sims[2].cycle, 4).dt_s.sum() > 0
