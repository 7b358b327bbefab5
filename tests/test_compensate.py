"""Waypoint compensation against independent truth: closed-form uniform currents (brentq),
flying the aim through the simulator, analytic integrals of the uncertainty."""

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from agent.estimation.compensate import AimPoint, compensate, compensate_plan, dac_aim
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.gp import DIRECT
from sim.flows import DoubleGyre, UniformFlow
from sim.vehicle import Vehicle, VehicleConfig, square_route


class FlowField:
    """Adapter: a sim flow (known exactly) with a constant per-point covariance."""

    def __init__(self, flow, cov_mps2=np.zeros((2, 2))):
        self.flow = flow
        self.cov = np.asarray(cov_mps2, dtype=float)
        self.calls = 0

    def predict(self, points_en_m):
        self.calls += 1
        p = np.asarray(points_en_m, dtype=float).reshape(-1, 2)
        return self.flow.velocity(p), np.broadcast_to(self.cov, (len(p), 2, 2)).copy()


class StdRampField:
    """Zero current whose per-axis std grows linearly with east: std = s0 + k * east."""

    def __init__(self, s0, k):
        self.s0, self.k = s0, k

    def predict(self, points_en_m):
        p = np.asarray(points_en_m, dtype=float).reshape(-1, 2)
        std = self.s0 + self.k * p[:, 0]
        cov = np.zeros((len(p), 2, 2))
        cov[:, 0, 0] = std**2
        cov[:, 1, 1] = (2 * std) ** 2
        return np.zeros((len(p), 2)), cov


def uniform_truth(w, p0, g, speed, r):
    """Aim and T for a uniform current, solved independently: |g - p0 - w T| = U T by brentq."""
    w, p0, g = (np.asarray(x, float) for x in (w, p0, g))
    c = g - p0
    f = lambda T: np.hypot(*(c - w * T)) - speed * T
    hi = 1.0
    while f(hi) > 0:
        hi *= 2
    T = brentq(f, 0.0, hi, xtol=1e-10)
    u = (c - w * T) / (speed * T)
    return p0 + u * (speed * T + r), T


def fly(flow, start, aim, speed=1.0, r=100.0):
    """Where the simulated vehicle (no GPS noise, DR started at the truth) surfaces steering at aim."""
    v = Vehicle(flow, start, VehicleConfig(speed_mps=speed, accept_radius_m=r, gps_std_m=0.0))
    v.run_leg(aim)
    return v.true_en_m


GYRES = [DoubleGyre(0.4, rotation_rad=0.6, offset_en_m=(-8e3, 15e3)),
         DoubleGyre(-0.3, rotation_rad=2.1, offset_en_m=(20e3, -30e3)),
         DoubleGyre(0.25, rotation_rad=4.0, offset_en_m=(5e3, 40e3))]
LEGS = [((0.0, 0.0), (25e3, 0.0)), ((-12e3, -12e3), (12e3, 14e3)), ((3e3, 3e3), (3e3, -20e3))]


@pytest.mark.parametrize("w", [(0.3, -0.2), (-0.5, 0.1), (0.0, 0.0), (0.05, 0.6)])
@pytest.mark.parametrize("r", [0.0, 100.0])
def test_uniform_current_aim_is_g_minus_wT(w, r):
    p0, g = np.array([1e3, -2e3]), np.array([21e3, 9e3])
    aim_true, T = uniform_truth(w, p0, g, 1.2, r)
    loose = compensate(FlowField(UniformFlow(*w)), p0, g, 1.2, r)  # default tol_m = 1 m
    assert loose.converged and np.hypot(*(fly(UniformFlow(*w), p0, loose.aim_en_m, 1.2, r) - g)) < 1.0
    tight = dict(tol_m=1e-6)
    for ap in (compensate(FlowField(UniformFlow(*w)), p0, g, 1.2, r, **tight), dac_aim(w, p0, g, 1.2, r, **tight)):
        assert ap.converged and ap.iterations <= 6  # preconditioned: quadratic convergence
        assert ap.duration_s == pytest.approx(T, rel=1e-9)
        np.testing.assert_allclose(ap.aim_en_m, aim_true, atol=1e-3)
        if r == 0.0:
            np.testing.assert_allclose(ap.aim_en_m, g - np.array(w) * T, atol=1e-3)
        np.testing.assert_allclose(ap.predicted_drift_en_m, np.array(w) * T, atol=1e-3)
        np.testing.assert_allclose(ap.predicted_arrival_en_m, g, atol=1e-3)
        np.testing.assert_allclose(ap.target_en_m, g)
        # The simulator agrees: flying the aim lands on the target.
        np.testing.assert_allclose(fly(UniformFlow(*w), p0, ap.aim_en_m, 1.2, r), g, atol=1e-3)


@pytest.mark.parametrize("flow", GYRES)
@pytest.mark.parametrize("leg", LEGS)
def test_double_gyre_flown_aim_arrives_within_5m(flow, leg):
    p0, g = np.array(leg[0]), np.array(leg[1])
    field = FlowField(flow)
    ap = compensate(field, p0, g, 1.0, 100.0)
    assert ap.converged and ap.iterations <= 15
    assert field.calls == ap.iterations  # one vectorised predict per iteration
    assert np.hypot(*(ap.predicted_arrival_en_m - g)) < 1.0
    miss = np.hypot(*(fly(flow, p0, ap.aim_en_m) - g))
    miss_uncompensated = np.hypot(*(fly(flow, p0, g) - g))
    assert miss < 5.0
    assert miss_uncompensated > 1000.0
    # Duration obeys the surfacing rule exactly: DR travels |aim - p0| - r at speed U.
    assert ap.duration_s == pytest.approx((np.hypot(*(ap.aim_en_m - p0)) - 100.0) / 1.0)


def test_coarser_step_still_accurate_and_fine_step_converges():
    flow, (p0, g) = GYRES[0], LEGS[1]
    for dt in (10.0, 300.0):
        ap = compensate(FlowField(flow), p0, g, 1.0, dt_s=dt)
        assert ap.converged
        assert np.hypot(*(fly(flow, np.array(p0), ap.aim_en_m) - g)) < 5.0


def test_constant_covariance_std_is_std_times_T():
    cov = np.array([[0.02**2, 0.3 * 0.02 * 0.05], [0.3 * 0.02 * 0.05, 0.05**2]])
    w, p0, g = (0.2, 0.1), np.array([0.0, 0.0]), np.array([-15e3, 20e3])
    ap = compensate(FlowField(UniformFlow(*w), cov), p0, g, 1.0, 100.0, tol_m=1e-6)
    _, T = uniform_truth(w, p0, g, 1.0, 100.0)
    np.testing.assert_allclose(ap.arrival_std_m, [0.02 * T, 0.05 * T], rtol=1e-9)
    np.testing.assert_allclose(ap.arrival_cov_m2, cov * T**2, rtol=1e-9)
    ap = compensate(FlowField(UniformFlow(*w), cov), p0, g, 1.0, 100.0, start_std_m=10.0, tol_m=1e-6)
    np.testing.assert_allclose(ap.arrival_std_m, np.hypot([0.02 * T, 0.05 * T], 10.0), rtol=1e-9)
    assert ap.cov_mode == "correlated"
    # DAC with a current std: the same analytic integral.
    ap = dac_aim(w, p0, g, 1.0, 100.0, current_std_mps=0.03, tol_m=1e-6)
    np.testing.assert_allclose(ap.arrival_std_m, [0.03 * T, 0.03 * T], rtol=1e-9)


def test_varying_std_integrates_along_the_path():
    s0, k, p0, g, r = 0.01, 1e-6, np.array([2e3, 0.0]), np.array([32e3, 0.0]), 100.0
    ap = compensate(StdRampField(s0, k), p0, g, 0.8, r)
    T = 30e3 / 0.8  # no current: aim r beyond g, surface at g
    integral = quad(lambda t: s0 + k * (p0[0] + 0.8 * t), 0.0, T)[0]
    assert ap.duration_s == pytest.approx(T)
    np.testing.assert_allclose(ap.arrival_std_m, [integral, 2 * integral], rtol=1e-9)


def _double_integral_var(var, length, speed, T):
    tau = length / speed
    return var * 2.0 * quad(lambda s: (T - s) * math.exp(-0.5 * (s / tau) ** 2), 0.0, T, limit=200)[0]


def test_joint_covariance_of_prior_gp_matches_double_integral():
    est = CurrentEstimator(kernel="standard", length_m=4e3, var_mps2=0.04, learn_every=0)
    p0, g = np.array([0.0, 0.0]), np.array([0.0, 30e3])
    ap = compensate(est, p0, g, 1.0, 100.0)
    assert ap.cov_mode == "joint" and ap.converged
    T = 30e3  # zero prior mean: a straight leg to g
    var = _double_integral_var(0.04, 4e3, 1.0, T)
    np.testing.assert_allclose(ap.arrival_std_m, [math.sqrt(var)] * 2, rtol=2e-3)
    # Below the fully correlated bound sigma * T (length scale < path).
    bound = compensate(est, p0, g, 1.0, 100.0, cov_mode="correlated")
    np.testing.assert_allclose(bound.arrival_std_m, [0.2 * T] * 2, rtol=1e-9)
    assert np.all(ap.arrival_std_m < 0.7 * bound.arrival_std_m)  # ~ sqrt(sqrt(2 pi) l / (U T)) = 0.58


def test_joint_covariance_after_observing_the_same_integral():
    """Observing ∫w along the path with noise R leaves P R / (P + R) (per axis, standard kernel)."""
    est = CurrentEstimator(kernel="standard", length_m=6e3, var_mps2=0.04, learn_every=0)
    p0, g, r = np.array([0.0, 0.0]), np.array([20e3, 0.0]), 100.0
    T = 20e3
    x, wq = np.polynomial.legendre.leggauss(48)
    t = 0.5 * T * (x + 1)
    nodes = np.column_stack([t, np.zeros_like(t)])
    R = 300.0**2
    est.gp_.add(nodes, 0.5 * T * wq, (0.0, 0.0), kind=DIRECT, fixed_var_m2=(R, R))
    ap = compensate(est, p0, g, 1.0, r)
    P = _double_integral_var(0.04, 6e3, 1.0, T)
    np.testing.assert_allclose(ap.arrival_std_m ** 2, [P * R / (P + R)] * 2, rtol=5e-3)
    with pytest.raises(ValueError, match="cov_mode"):
        compensate(FlowField(UniformFlow(0, 0)), p0, g, 1.0, cov_mode="joint")


def test_plan_legs_chain_from_predicted_arrivals():
    flow = GYRES[1]
    field = FlowField(flow)
    start = np.array([-12.5e3, -12.5e3])
    targets = square_route(25e3)[[1, 2, 3, 0, 1]]
    legs = compensate_plan(field, start, targets, 1.0, 100.0)
    assert len(legs) == len(targets)
    np.testing.assert_allclose(legs[0].start_en_m, start)
    for prev, leg, target in zip(legs, legs[1:], targets[1:]):
        np.testing.assert_allclose(leg.start_en_m, prev.predicted_arrival_en_m)
        np.testing.assert_allclose(leg.target_en_m, target)
    # Each leg equals a single compensation from that start; flying the chain lands on every target.
    single = compensate(field, legs[2].start_en_m, targets[2], 1.0, 100.0)
    np.testing.assert_allclose(single.aim_en_m, legs[2].aim_en_m)
    v = Vehicle(flow, start, VehicleConfig(gps_std_m=0.0))
    for leg, target in zip(legs, targets):
        v.reset_dr(leg.start_en_m)
        v.run_leg(leg.aim_en_m)
        assert np.hypot(*(v.true_en_m - target)) < 5.0 * len(legs)


def test_target_within_accept_radius_of_start():
    p0, g = np.array([10.0, 20.0]), np.array([60.0, 90.0])  # 86 m away
    ap = compensate(FlowField(UniformFlow(0.5, 0.0)), p0, g, 1.0, 100.0)
    assert isinstance(ap, AimPoint)
    np.testing.assert_array_equal(ap.aim_en_m, g)
    np.testing.assert_array_equal(ap.predicted_arrival_en_m, p0)
    assert ap.duration_s == 0.0 and ap.converged and ap.iterations == 0
    np.testing.assert_array_equal(ap.predicted_drift_en_m, [0.0, 0.0])
    # ... and the simulator agrees it would not dive.
    assert Vehicle(UniformFlow(0.5, 0.0), p0).time_to_arrive_s(ap.aim_en_m) == 0.0


@pytest.mark.parametrize("bad, name", [
    (dict(start_en_m=(np.nan, 0.0)), "start_en_m"),
    (dict(target_en_m=(0.0, np.inf)), "target_en_m"),
    (dict(target_en_m=(1.0, 2.0, 3.0)), "target_en_m"),
    (dict(speed_mps=np.nan), "speed_mps"),
    (dict(speed_mps=0.0), "speed_mps"),
    (dict(speed_mps=-1.0), "speed_mps"),
    (dict(accept_radius_m=-1.0), "accept_radius_m"),
    (dict(dt_s=0.0), "dt_s"),
    (dict(max_iter=0), "max_iter"),
])
def test_bad_inputs_raise_naming_the_input(bad, name):
    kw = dict(start_en_m=(0.0, 0.0), target_en_m=(10e3, 0.0), speed_mps=1.0) | bad
    with pytest.raises(ValueError, match=name):
        compensate(FlowField(UniformFlow(0.1, 0.0)), **kw)
    if name in ("start_en_m", "target_en_m", "speed_mps"):
        with pytest.raises(ValueError, match=name):
            dac_aim((0.1, 0.0), **kw)
    with pytest.raises(ValueError, match="current_en_mps"):
        dac_aim((np.nan, 0.0), (0, 0), (1e4, 0), 1.0)


def test_non_finite_field_raises():
    class NanField:
        def predict(self, p):
            n = len(np.asarray(p).reshape(-1, 2))
            return np.full((n, 2), np.nan), np.zeros((n, 2, 2))

    with pytest.raises(ValueError, match="non-finite"):
        compensate(NanField(), (0, 0), (1e4, 0), 1.0)


@pytest.mark.parametrize("w", [(-1.5, 0.0), (-1.0, 0.0), (0.0, 1.5), (-0.7, 1.2)])
def test_current_too_strong_returns_best_aim_not_converged(w):
    p0, g = np.array([0.0, 0.0]), np.array([25e3, 0.0])
    ap = compensate(FlowField(UniformFlow(*w)), p0, g, 1.0, 100.0, max_iter=30)
    assert not ap.converged
    for x in (ap.aim_en_m, ap.predicted_arrival_en_m, ap.predicted_drift_en_m, ap.arrival_std_m):
        assert np.all(np.isfinite(x))
    assert math.isfinite(ap.duration_s) and ap.iterations == 30
    # The returned prediction is what the simulator does with that aim.
    if ap.duration_s > 0:
        np.testing.assert_allclose(fly(UniformFlow(*w), p0, ap.aim_en_m), ap.predicted_arrival_en_m, atol=1e-3)


def test_strong_tailwind_still_solvable():
    """|w| > U with the target downstream has an exact solution (the cone of reachable headings)."""
    w, p0, g = (1.5, 0.0), np.array([0.0, 0.0]), np.array([25e3, 2e3])
    ap = compensate(FlowField(UniformFlow(*w)), p0, g, 1.0, 100.0)
    assert ap.converged
    assert np.hypot(*(fly(UniformFlow(*w), p0, ap.aim_en_m) - g)) < 1.0  # tol_m


def test_a_cross_current_near_the_vehicle_speed_is_capped_at_two_legs():
    """c = 0.95 U across a 1 km leg: the exact aim is L c / sqrt(U^2 - c^2) = 3.0 legs upstream;
    the plan pulls it back to 2 legs, says so, and predicts what flying that aim really does."""
    flow = UniformFlow(0.0, 0.95)
    start, target = np.array([0.0, 0.0]), np.array([1000.0, 0.0])
    free = compensate_plan(FlowField(flow), start, target[None], 1.0, 100.0, max_shift_legs=None)[0]
    assert free.converged and free.limit == "" and np.hypot(*(free.aim_en_m - target)) > 2.5e3
    leg = compensate_plan(FlowField(flow), start, target[None], 1.0, 100.0)[0]
    assert "capped at 2000 m" in leg.limit
    assert np.hypot(*(leg.aim_en_m - target)) == pytest.approx(2000.0)
    np.testing.assert_allclose((leg.aim_en_m - target) / 2000.0, (free.aim_en_m - target) / np.hypot(*(free.aim_en_m - target)))
    np.testing.assert_allclose(fly(flow, start, leg.aim_en_m), leg.predicted_arrival_en_m, atol=2.0)


def test_a_current_too_strong_to_make_keeps_the_intended_waypoint():
    flow = UniformFlow(-1.5, 0.0)           # 1.5 m/s against a 1 m/s vehicle
    start, targets = np.array([0.0, 0.0]), np.array([[25e3, 0.0], [25e3, 5e3]])
    legs = compensate_plan(FlowField(flow), start, targets, 1.0, 100.0)
    assert "current too strong for 1.00 m/s" in legs[0].limit and "intended waypoint kept" in legs[0].limit
    np.testing.assert_array_equal(legs[0].aim_en_m, targets[0])
    np.testing.assert_allclose(fly(flow, start, targets[0]), legs[0].predicted_arrival_en_m, atol=2.0)
    np.testing.assert_allclose(legs[1].start_en_m, legs[0].predicted_arrival_en_m)   # the chain goes on from there


def test_ordinary_legs_are_not_limited():
    legs = compensate_plan(FlowField(UniformFlow(0.2, -0.1)), (0.0, 0.0), [[5e3, 0.0], [5e3, 5e3]], 1.0, 100.0)
    assert all(leg.converged and leg.limit == "" for leg in legs)


class TidalField:
    """A uniform current turning in time, w(t) = A (cos ωt, sin ωt): it exists only at a time."""

    A, OMEGA = 0.3, 2 * np.pi / 44712.0       # M2

    def predict(self, points_en_m, time_s=None):
        assert time_s is not None, "a field that changes in time must be asked at a time"
        t = np.broadcast_to(np.asarray(time_s, float), (len(points_en_m),))
        w = self.A * np.column_stack([np.cos(self.OMEGA * t), np.sin(self.OMEGA * t)])
        return w, np.zeros((len(t), 2, 2))


def test_a_time_varying_field_is_integrated_at_the_times_the_vehicle_is_there():
    t0 = 9000.0
    legs = compensate_plan(TidalField(), (0.0, 0.0), [[8e3, 0.0], [8e3, 8e3]], 1.0, 100.0, start_time_s=t0)
    a, om = TidalField.A, TidalField.OMEGA
    for leg in legs:
        t1 = t0 + leg.duration_s          # analytic ∫ w dt over the leg's own interval
        exact = a / om * np.array([np.sin(om * t1) - np.sin(om * t0), np.cos(om * t0) - np.cos(om * t1)])
        np.testing.assert_allclose(leg.predicted_drift_en_m, exact, atol=0.5)
        np.testing.assert_allclose(leg.predicted_arrival_en_m, leg.target_en_m, atol=2.0)
        t0 = t1
