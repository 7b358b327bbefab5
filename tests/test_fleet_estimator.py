"""Several vehicles in one estimate: one field, each vehicle's own speed scale, heading bias and noise."""

import math

import numpy as np

from agent.core.records import Cycle
from agent.estimation.ensemble import Ensemble
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.gp import FunctionalGP
from agent.estimation.kernels import Incompressible
from agent.estimation.noise import DriftNoise, FleetNoise
from agent.estimation.prior import log_posterior
from sim.flows import DoubleGyre, UniformFlow
from sim.vehicle import VehicleConfig, run_route, square_route
from tests.support.finite_differences import gradient_fd

LEGS = np.array([[0.0, 10e3], [-10e3, 10e3], [0.0, 10e3], [0.0, 0.0]])   # N, W, E, S from the origin


def misled(cycle: Cycle, scale: float, bias_rad: float, vehicle: str) -> Cycle:
    """The dive as a vehicle whose dead reckoning runs `scale` times too slow and turned `bias_rad`
    clockwise of its true course records it."""
    c, s = math.cos(-bias_rad), math.sin(-bias_rad)
    dr = cycle.dr_en_m[0] + ((cycle.dr_en_m - cycle.dr_en_m[0]) / scale) @ np.array([[c, -s], [s, c]]).T
    return Cycle(cycle.time_s, dr, cycle.fix_en_m, cycle.start_std_m, cycle.fix_std_m, vehicle=vehicle)


def fleet_dives(flow, errors: dict, start_s: dict, seed=7) -> list[Cycle]:
    """Each vehicle's N/W/E/S dives (flown at its true speed, dead-reckoned with its errors), all in
    order of surfacing."""
    out = []
    for k, (name, (scale, bias)) in enumerate(errors.items()):
        sims = run_route(flow, LEGS + 2e3 * k, 2e3 * k * np.ones(2), 4,
                         VehicleConfig(speed_mps=scale, gps_std_m=5.0), seed=seed + k)
        for sc in sims:
            c = misled(sc.cycle, scale, bias, name)
            out.append(Cycle(c.time_s + start_s[name], c.dr_en_m, c.fix_en_m, 5.0, 5.0, vehicle=name))
    return sorted(out, key=lambda c: c.surface_time_s)


def test_each_vehicle_gets_back_its_own_speed_scale_and_heading_bias():
    flow = UniformFlow(0.3 * math.cos(0.6), 0.3 * math.sin(0.6))
    errors = {"slow": (1.3, 0.0), "turned": (0.85, math.radians(4.0))}
    cycles = fleet_dives(flow, errors, {"slow": 0.0, "turned": 1800.0})
    est = CurrentEstimator(length_m=100e3, var_mps2=0.1, learn_every=0)
    for c in cycles:
        est.add_cycle(c)
    est.refine()
    assert est.vehicles_ == ("slow", "turned")
    for name, (scale, bias) in errors.items():
        got = est.vehicle_errors(name)
        assert abs(got["speed_scale"] - scale) < 0.05 * scale, (name, got)
        assert abs(got["heading_bias_rad"] - bias) < max(0.01, 3 * got["heading_bias_std_rad"]), (name, got)
        assert est.hyperparameters_[f"speed_scale_{name}"] == got["speed_scale"]
    probe = np.array([[0.0, 5e3], [-5e3, 10e3]])
    assert np.hypot(*(est.predict(probe)[0] - flow.velocity(probe)).T).max() < 0.05
    # the own vehicle has none of the unknowns: nothing was learned for it
    assert est.speed_scale_ == 1.0 and "speed_scale" not in est.hyperparameters_


def test_a_fleet_of_one_named_vehicle_is_the_single_vehicle_estimator():
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    sims = run_route(flow, np.roll(route, -1, axis=0), route[0], 5, VehicleConfig(gps_std_m=10.0), seed=3)
    own = CurrentEstimator(learn_speed_scale=True, learn_every=1)
    named = CurrentEstimator(learn_every=1)
    for sc in sims:
        a = own.add_cycle(sc.cycle)
        b = named.add_cycle(Cycle(sc.cycle.time_s, sc.cycle.dr_en_m, sc.cycle.fix_en_m, 10.0, 10.0, vehicle="g1"))
        np.testing.assert_allclose(a.predicted_drift_en_m, b.predicted_drift_en_m, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.current_en_mps, b.current_en_mps, rtol=1e-9, atol=1e-12)
    pts = np.array([[0.0, 0.0], [5e3, -8e3]])
    np.testing.assert_allclose(own.predict(pts)[0], named.predict(pts)[0], rtol=1e-9, atol=1e-12)
    hyper = named.hyperparameters_
    assert hyper["speed_scale_g1"] == own.speed_scale_
    assert hyper["noise_g1_rel"] == own.hyperparameters_["noise_rel"]


def test_a_vehicle_joining_changes_nothing_until_its_first_dive_and_then_conditions_the_field():
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    sims = run_route(flow, np.roll(route, -1, axis=0), route[0], 4, VehicleConfig(gps_std_m=10.0), seed=4)
    est = CurrentEstimator(learn_every=0)
    for sc in sims[:3]:
        est.add_cycle(sc.cycle)
    pts = np.array([[0.0, 0.0], [12e3, 12e3]])
    before = est.predict(pts)
    state = est._admit(est._fitted(), "other")   # what its first dive finds before solving
    np.testing.assert_array_equal(state.gp.factor, est.gp_.factor)
    np.testing.assert_array_equal(state.gp.predict(np.column_stack([pts, np.full(2, est.latest_time_s_)]))[0],
                                  before[0])
    other = sims[3].cycle
    est.add_cycle(Cycle(other.time_s, other.dr_en_m, other.fix_en_m, 10.0, 10.0, vehicle="other"))
    assert est.gp_.n_linear == 2 and est.vehicles_ == ("other",)
    assert not np.allclose(est.predict(pts)[0], before[0])


def test_each_drift_has_its_own_vehicles_noise_and_the_gradient_is_exact():
    parts = (DriftNoise(1e-3, 0.02, label="a"), DriftNoise(5e-3, 0.08, distance_rel=0.03, label="b"))
    noise = FleetNoise(parts)
    rng = np.random.default_rng(2)
    feats = np.column_stack([rng.uniform(1e3, 2e4, 6), rng.uniform(1e3, 2e4, 6), rng.uniform(0, 600, 6),
                             rng.uniform(0, 300, 6), [0, 1, 1, 0, 1, 0]])
    drift = rng.uniform(10, 500, 6)
    want = [parts[int(f[-1])].extra_var_m2(f[:-1], d) for f, d in zip(feats, drift)]
    np.testing.assert_allclose(noise.extra_var_m2(feats, drift), want, rtol=1e-15)
    assert set(noise.hyperparameters()) == {f"{v}_{k}" for v in "ab" for k in DriftNoise().hyperparameters()}
    # the learning objective's gradient in every part's scales, against central differences
    gp = FunctionalGP(Incompressible(30e3, 0.05), noise)
    for f, d in zip(feats, drift):
        nodes = np.column_stack([rng.uniform(-2e4, 2e4, (4, 2)), np.zeros(4)])
        gp.add(nodes, rng.uniform(1e3, 4e3, 4), rng.normal(0, d, 2), fixed_var_m2=(25.0, 25.0), features=f)
    value = log_posterior(gp, gp.kernel, noise)
    x = np.concatenate([gp.kernel.theta, noise.theta]) + 0.1
    np.testing.assert_allclose(value(x)[1], gradient_fd(lambda y: value(y, with_grad=False)[0], x, h=1e-5),
                               rtol=1e-5, atol=1e-6)


def test_the_ensemble_fuses_vehicles_in_every_member():
    flow = UniformFlow(0.2, -0.1)
    cycles = fleet_dives(flow, {"a": (1.1, 0.0), "b": (0.9, 0.0)}, {"a": 0.0, "b": 900.0})
    ens = Ensemble(members=("persistence", "static"), learn_every=0, latitude_deg=43.0)
    for c in cycles:
        ens.add_cycle(c)
    assert all(m.vehicles_ == ("a", "b") for m in ens.members_.values())
    mean, cov = ens.predict_drift(cycles[-1].time_s + 3600.0, cycles[-1].dr_en_m, vehicle="a")
    assert np.all(np.isfinite(mean)) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert abs(ens.vehicle_errors("b")["speed_scale"] - 0.9) < 0.1
