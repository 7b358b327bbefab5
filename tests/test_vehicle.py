"""Vehicle kinematics against analytic solutions, a high-accuracy ODE reference and statistics."""

import math
import time

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from agent.core.records import Cycle
from sim.flows import DoubleGyre, GaussianEddy, UniformFlow
from sim.vehicle import SimCycle, Vehicle, VehicleConfig, run_route, square_route

GYRE = DoubleGyre(0.4, rotation_rad=0.6, offset_en_m=(-8e3, 15e3))


def test_square_route_corners():
    r = square_route(side_m=10.0, center_en_m=(100.0, -50.0))
    np.testing.assert_array_equal(r, [[95, -55], [105, -55], [105, -45], [95, -45]])
    # Counter-clockwise: positive signed area (shoelace).
    e, n = r.T
    assert 0.5 * np.sum(e * np.roll(n, -1) - np.roll(e, -1) * n) == pytest.approx(100.0)
    assert square_route().shape == (4, 2)


def test_uniform_current_drift_is_w_times_T_and_dr_is_straight():
    w = np.array([0.15, -0.08])
    cfg = VehicleConfig()
    cycles = run_route(UniformFlow(*w), square_route(), (-12.5e3, 12.5e3), 4, cfg, seed=2)
    for sc in cycles:
        c = sc.cycle
        T = c.duration_s
        np.testing.assert_allclose(sc.true_drift_en_m, w * T, atol=1e-6)
        # Truth = start + (v + w) t, DR = start + v t, with v of length speed_mps.
        steps = np.diff(c.dr_en_m, axis=0)
        dts = np.diff(c.time_s)
        np.testing.assert_allclose(np.linalg.norm(steps, axis=1), cfg.speed_mps * dts, rtol=1e-9)
        v = steps[0] / dts[0]
        np.testing.assert_allclose(steps, np.outer(dts, v), atol=1e-7)  # one direction throughout
        elapsed = c.time_s - c.time_s[0]
        np.testing.assert_allclose(sc.true_en_m, sc.true_en_m[0] + np.outer(elapsed, v + w), atol=1e-6)
        # Heads at the aim from the start fix.
        to_aim = sc.aim_en_m - c.dr_en_m[0]
        np.testing.assert_allclose(v, cfg.speed_mps * to_aim / np.linalg.norm(to_aim), atol=1e-12)


def test_rk4_truth_matches_accurate_reference_in_double_gyre():
    cfg = VehicleConfig()
    cycles = run_route(GYRE, square_route(), (0.0, 0.0), 3, cfg, seed=4)
    for sc in cycles:
        c = sc.cycle
        v = cfg.speed_mps * (sc.aim_en_m - c.dr_en_m[0]) / np.linalg.norm(sc.aim_en_m - c.dr_en_m[0])
        t = c.time_s - c.time_s[0]
        ref = solve_ivp(lambda _t, x: v + GYRE(x)[0], (0.0, t[-1]), sc.true_en_m[0],
                        method="DOP853", rtol=1e-11, atol=1e-6, t_eval=t)
        assert ref.success
        assert np.max(np.linalg.norm(ref.y.T - sc.true_en_m, axis=1)) < 0.5
        # Not trivially satisfied: the current moved the vehicle by kilometres.
        assert np.linalg.norm(sc.true_drift_en_m) > 1e3


def test_truth_starts_at_start_and_legs_chain():
    start = np.array([3e3, -4e3])
    cycles = run_route(GYRE, square_route(), start, 6, seed=9)
    np.testing.assert_array_equal(cycles[0].true_en_m[0], start)
    assert cycles[0].cycle.time_s[0] == 0.0
    for prev, sc in zip(cycles, cycles[1:]):
        np.testing.assert_array_equal(sc.cycle.dr_en_m[0], prev.cycle.fix_en_m)  # DR restarts at the fix
        np.testing.assert_array_equal(sc.true_en_m[0], prev.true_en_m[-1])
        assert sc.cycle.time_s[0] == prev.cycle.time_s[-1]  # no surface time
    for sc in cycles:
        assert isinstance(sc, SimCycle) and isinstance(sc.cycle, Cycle)
        assert sc.true_en_m.shape == sc.cycle.dr_en_m.shape == (len(sc.cycle.time_s), 2)
        assert sc.cycle.start_std_m == sc.cycle.fix_std_m == 10.0


def test_surfacing_exactly_on_accept_radius_and_sampling():
    cfg = VehicleConfig(accept_radius_m=250.0, dt_s=7.0)
    route = square_route(side_m=20e3, center_en_m=(1e3, 2e3))
    cycles = run_route(GYRE, route, (0.0, 0.0), 5, cfg, seed=1)
    for k, sc in enumerate(cycles):
        c = sc.cycle
        np.testing.assert_array_equal(sc.target_en_m, route[k % 4])
        np.testing.assert_array_equal(sc.aim_en_m, sc.target_en_m)
        d = np.linalg.norm(c.dr_en_m - sc.aim_en_m, axis=1)
        assert d[-1] == pytest.approx(250.0, abs=1e-6)
        assert np.all(d[:-1] > 250.0)  # the first time DR comes within the radius
        dts = np.diff(c.time_s)
        np.testing.assert_allclose(dts[:-1], 7.0, rtol=1e-12)
        assert 0 < dts[-1] <= 7.0 + 1e-9
        # Duration = (distance − radius) / speed, exactly.
        assert c.duration_s == pytest.approx((d[0] - 250.0) / cfg.speed_mps, rel=1e-12)


def test_miss_is_distance_of_true_end_to_target():
    cycles = run_route(GYRE, square_route(), (0.0, 0.0), 4, seed=3)
    for sc in cycles:
        assert sc.miss_m == pytest.approx(math.dist(sc.true_en_m[-1], sc.target_en_m), rel=1e-15)
        # What the current did: displacement of truth minus that of DR (the start fix error excluded).
        c = sc.cycle
        np.testing.assert_allclose(sc.true_drift_en_m, (sc.true_en_m[-1] - sc.true_en_m[0])
                                   - (c.dr_en_m[-1] - c.dr_en_m[0]), atol=1e-9)
        # The measured drift differs from it by the GPS errors at both ends only.
        start_err = c.dr_en_m[0] - sc.true_en_m[0]
        end_err = c.fix_en_m - sc.true_en_m[-1]
        np.testing.assert_allclose(c.drift_en_m, sc.true_drift_en_m + end_err - start_err, atol=1e-6)


def test_fix_noise_statistics():
    sigma = 7.0
    veh = Vehicle(UniformFlow(0, 0), (100.0, -30.0), VehicleConfig(gps_std_m=sigma), rng=11)
    fixes = np.array([veh.gps_fix() for _ in range(20000)]) - [100.0, -30.0]
    assert np.all(np.abs(fixes.mean(axis=0)) < 4 * sigma / math.sqrt(20000))
    np.testing.assert_allclose(fixes.std(axis=0), sigma, rtol=0.03)
    assert abs(np.corrcoef(fixes.T)[0, 1]) < 0.03
    # In a route: fix − true end is that noise too.
    cycles = run_route(GaussianEddy((0, 0), 10e3, 0.3), square_route(), (0, 0), 40,
                       VehicleConfig(gps_std_m=sigma, speed_mps=3.0, dt_s=60.0), seed=5)
    err = np.array([sc.cycle.fix_en_m - sc.true_en_m[-1] for sc in cycles])
    assert 0.6 * sigma < err.std() < 1.4 * sigma


def test_deterministic_for_a_seed():
    a = run_route(GYRE, square_route(), (0, 0), 3, seed=21)
    b = run_route(GYRE, square_route(), (0, 0), 3, seed=21)
    c = run_route(GYRE, square_route(), (0, 0), 3, seed=22)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.cycle.time_s, y.cycle.time_s)
        np.testing.assert_array_equal(x.cycle.dr_en_m, y.cycle.dr_en_m)
        np.testing.assert_array_equal(x.cycle.fix_en_m, y.cycle.fix_en_m)
        np.testing.assert_array_equal(x.true_en_m, y.true_en_m)
    assert not np.array_equal(a[0].cycle.fix_en_m, c[0].cycle.fix_en_m)


def test_aim_callback_is_honoured():
    calls = []

    def aim(k, start_fix, target):
        calls.append((k, start_fix.copy(), target.copy()))
        return target + np.array([500.0 * (k + 1), -300.0])

    route = square_route()
    cycles = run_route(GYRE, route, (0, 0), 5, seed=6, aim=aim)
    assert [k for k, _, _ in calls] == list(range(5))
    for k, (sc, (_, start_fix, target)) in enumerate(zip(cycles, calls)):
        np.testing.assert_array_equal(target, route[k % 4])
        np.testing.assert_array_equal(start_fix, sc.cycle.dr_en_m[0])
        expected_aim = route[k % 4] + [500.0 * (k + 1), -300.0]
        np.testing.assert_array_equal(sc.aim_en_m, expected_aim)
        np.testing.assert_array_equal(sc.target_en_m, route[k % 4])
        assert np.linalg.norm(sc.cycle.dr_en_m[-1] - expected_aim) == pytest.approx(100.0, abs=1e-6)
        assert sc.miss_m == pytest.approx(math.dist(sc.true_en_m[-1], route[k % 4]))


def test_max_leg_ends_a_leg_that_never_arrives():
    cfg = VehicleConfig(max_leg_s=95.0)
    veh = Vehicle(UniformFlow(0.1, 0.0), (0.0, 0.0), cfg, rng=0)
    t, dr, truth = veh.run_leg((1e6, 0.0))
    assert t[-1] == pytest.approx(95.0) and len(t) == 11
    np.testing.assert_allclose(truth[-1], [95.0 * 1.1, 0.0], atol=1e-9)
    assert not veh.dr_arrived((1e6, 0.0))
    zero_speed = Vehicle(UniformFlow(0, 0), (0, 0), VehicleConfig(speed_mps=0.0, max_leg_s=30.0), rng=0)
    assert zero_speed.run_leg((1e3, 0))[0][-1] == pytest.approx(30.0)


def test_stepwise_vehicle_api():
    w = np.array([0.2, 0.1])
    veh = Vehicle(UniformFlow(*w), (10.0, 20.0), VehicleConfig(speed_mps=2.0), rng=0, time_s=5.0)
    np.testing.assert_array_equal(veh.dr_en_m, [10.0, 20.0])
    veh.reset_dr([0.0, 0.0])
    v = veh.water_velocity_towards([300.0, 400.0])
    np.testing.assert_allclose(v, [1.2, 1.6])
    assert veh.time_to_arrive_s([300.0, 400.0]) == pytest.approx((500.0 - 100.0) / 2.0)
    veh.step(10.0, v)
    np.testing.assert_allclose(veh.dr_en_m, [12.0, 16.0])
    np.testing.assert_allclose(veh.true_en_m, [10.0 + 14.0, 20.0 + 17.0])
    assert veh.time_s == 15.0
    assert not veh.dr_arrived([300.0, 400.0])
    veh.step(190.0, v)
    assert veh.dr_arrived([300.0, 400.0])  # exactly on the 100 m circle
    np.testing.assert_array_equal(veh.water_velocity_towards(veh.dr_en_m), [0.0, 0.0])
    with pytest.raises(ValueError, match="dt_s"):
        veh.step(-1.0, v)
    with pytest.raises(ValueError, match="already within"):
        veh.run_leg([300.0, 400.0])
    # A state array handed out is a copy.
    veh.true_en_m[0] = 1e9
    assert veh.true_en_m[0] < 1e6


def test_stepwise_rk4_in_eddy_matches_reference():
    eddy = GaussianEddy((0.0, 0.0), 3e3, 0.8)
    veh = Vehicle(eddy, (-4e3, 0.0), rng=0)
    v = veh.water_velocity_towards((4e3, 500.0))
    for _ in range(600):
        veh.step(10.0, v)
    ref = solve_ivp(lambda _t, x: v + eddy(x)[0], (0.0, 6000.0), [-4e3, 0.0],
                    method="DOP853", rtol=1e-12, atol=1e-8)
    assert np.linalg.norm(ref.y[:, -1] - veh.true_en_m) < 0.05


def test_plain_callable_flow_works():
    w = np.array([0.05, 0.02])
    cycles = run_route(lambda p: np.tile(w, (np.atleast_2d(p).shape[0], 1)), square_route(5e3),
                       (0, 0), 2, seed=0)
    for sc in cycles:
        np.testing.assert_allclose(sc.true_drift_en_m, w * sc.cycle.duration_s, atol=1e-6)


def test_fast_enough():
    route = square_route()
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        cycles = run_route(GYRE, route, route[3], 8, seed=0)
        best = min(best, time.perf_counter() - t0)
    assert sum(len(sc.cycle.time_s) for sc in cycles) > 15000
    assert best < 0.5


def test_rk4_is_fourth_order():
    eddy = GaussianEddy((0.0, 0.0), 3e3, 0.8)
    start, aim, T = (-4e3, 0.0), (4e3, 500.0), 4000.0
    probe = Vehicle(eddy, start, rng=0)
    v = probe.water_velocity_towards(aim)
    ref = solve_ivp(lambda _t, x: v + eddy(x)[0], (0.0, T), start, method="DOP853",
                    rtol=1e-13, atol=1e-9).y[:, -1]
    errors = []
    for dt in (100.0, 50.0):
        veh = Vehicle(eddy, start, rng=0)
        for _ in range(int(T / dt)):
            veh.step(dt, v)
        errors.append(np.linalg.norm(veh.true_en_m - ref))
    assert 16 / 1.6 < errors[0] / errors[1] < 16 * 1.6  # halving the step divides the error by 2⁴
