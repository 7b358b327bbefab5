"""The space-time prior: static limit, divergence-free at every instant, dense brute force,
forecasts in time, learning of amplitudes, and the learned speed scale."""

import math

import numpy as np
import pytest

from agent.core.records import Cycle
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.gp import DRIFT, FunctionalGP
from agent.estimation.noise import DriftNoise
from agent.estimation.kernels import Incompressible, SpaceTime, Sum
from agent.estimation.time_factors import Oscillation, TimeMatern52, TimeSE, inertial_period_s
from sim.flows import DoubleGyre, UniformFlow
from sim.unsteady import TidalEllipse, WithTide
from sim.vehicle import VehicleConfig, run_route, square_route
from tests.support.finite_differences import divergence_fd, vorticity_fd

HOUR = 3600.0


def gyre_cycles(n=6, seed=4):
    flow = DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3))
    route = square_route(25e3, (3e3, -2e3))
    return flow, run_route(flow, np.roll(route, -1, axis=0), route[0], n, VehicleConfig(gps_std_m=10.0), seed=seed)


@pytest.mark.parametrize("learn_every", [0, 1])
@pytest.mark.parametrize("time_model", ["se", "matern52"])
def test_infinite_coherence_time_reproduces_the_static_estimator_exactly(time_model, learn_every):
    """tau = inf is the static estimator, with or without learning (tau stays infinite)."""
    _, cycles = gyre_cycles(4)
    static = CurrentEstimator(learn_every=learn_every)
    timed = CurrentEstimator(time_model=time_model, tau_s=math.inf, learn_every=learn_every)
    probe = np.random.default_rng(0).uniform(-20e3, 20e3, size=(7, 2))
    for sc in cycles:
        a, b = static.add_cycle(sc.cycle), timed.add_cycle(sc.cycle)
        np.testing.assert_array_equal(a.current_en_mps, b.current_en_mps)
        np.testing.assert_array_equal(a.predicted_drift_en_m, b.predicted_drift_en_m)
    for t in (None, cycles[0].cycle.dive_time_s, 1e7):
        np.testing.assert_array_equal(static.predict(probe, t)[0], timed.predict(probe, t)[0])
        np.testing.assert_array_equal(static.predict(probe, t)[1], timed.predict(probe, t)[1])
    assert timed.hyperparameters_ == static.hyperparameters_   # tau is not among them


def test_space_time_estimate_is_divergence_free_at_every_instant():
    _, cycles = gyre_cycles(4)
    est = CurrentEstimator(time_model="se", tau_s=12 * HOUR, constituents=("M2", "K1", "inertial"),
                           latitude_deg=43.0, tide_var_mps2=0.01, learn_every=0)
    for sc in cycles:
        est.add_cycle(sc.cycle)
    grid = np.random.default_rng(1).uniform(-15e3, 15e3, size=(30, 2))
    t_end = cycles[-1].cycle.surface_time_s
    for t in (cycles[0].cycle.dive_time_s, 0.5 * t_end, t_end, t_end + 6 * HOUR):
        f = lambda x: est.predict(x, t)[0]
        ratio = np.abs(divergence_fd(f, grid)).mean() / np.abs(vorticity_fd(f, grid)).mean()
        assert ratio < 1e-6
        # the current is the curl of the streamfunction at the same time
        h = 1.0
        psi = lambda x: est.streamfunction(x, t)
        curl = np.column_stack([(psi(grid + [0, h]) - psi(grid - [0, h])) / (2 * h),
                                -(psi(grid + [h, 0]) - psi(grid - [h, 0])) / (2 * h)])
        np.testing.assert_allclose(curl, f(grid), rtol=1e-5, atol=1e-9)


KERNEL = Sum((SpaceTime(Incompressible(15e3, 0.1), TimeMatern52(8 * HOUR)),
              SpaceTime(Incompressible(200e3, 0.02, label="tide"), Oscillation(12.42 * HOUR, 5 * 86400.0), label="M2")))


def test_functional_gp_in_space_time_matches_dense_conditioning():
    rng = np.random.default_rng(2)
    noise = DriftNoise(2e-3, 0.02, 0.01)
    gp = FunctionalGP(KERNEL, noise)
    obs = []
    for k in range(6):
        m = int(rng.integers(1, 5))
        nodes = np.column_stack([rng.uniform(-30e3, 30e3, size=(m, 2)), rng.uniform(0, 2 * 86400.0, size=m)])
        weights = rng.uniform(100, 3000, size=m)
        value = rng.normal(0, 500, size=2)
        gp.add(nodes, weights, value, kind=DRIFT, fixed_var_m2=(50.0, 50.0), features=(weights.sum(), 0.0, 0.0, 0.0))
        obs.append((nodes, weights, value))
    pts = np.column_stack([rng.uniform(-30e3, 30e3, size=(4, 2)), rng.uniform(0, 3 * 86400.0, size=4)])

    def k(a, b):
        return KERNEL.cov(a[None], b[None])[0, 0]

    n = len(obs)
    koo = np.zeros((2 * n, 2 * n))
    kxo = np.zeros((2 * len(pts), 2 * n))
    for i, (ni, wi, _) in enumerate(obs):
        for j, (nj, wj, _) in enumerate(obs):
            koo[2 * i:2 * i + 2, 2 * j:2 * j + 2] = sum(wa * wb * k(a, b) for a, wa in zip(ni, wi) for b, wb in zip(nj, wj))
        for q, x in enumerate(pts):
            kxo[2 * q:2 * q + 2, 2 * i:2 * i + 2] = sum(wa * k(x, a) for a, wa in zip(ni, wi))
        r = 50.0 + (noise.rate_mps * wi.sum()) ** 2 + (noise.rel * np.hypot(*obs[i][2])) ** 2
        koo[2 * i:2 * i + 2, 2 * i:2 * i + 2] += r * np.eye(2)
    z = np.concatenate([o[2] for o in obs])
    mean, cov = gp.predict(pts)
    np.testing.assert_allclose(mean.reshape(-1), kxo @ np.linalg.solve(koo, z), rtol=1e-8, atol=1e-12)
    kxx = np.block([[k(a, b) for b in pts] for a in pts])
    full = kxx - kxo @ np.linalg.solve(koo, kxo.T)
    for q in range(len(pts)):
        np.testing.assert_allclose(cov[q], full[2 * q:2 * q + 2, 2 * q:2 * q + 2], rtol=1e-7, atol=1e-12)


def test_forecast_uncertainty_grows_with_lead_time_as_the_time_kernel_says():
    tau = 10 * HOUR
    est = CurrentEstimator(time_model="se", tau_s=tau, length_m=50e3, var_mps2=0.04, learn_every=0)
    pts = np.array([[0.0, 0.0]])
    est.add_current_measurements(pts, [[0.2, -0.1]], 1e-4, time_s=0.0)
    leads = np.array([0.0, 0.5, 1.0, 2.0, 4.0]) * tau
    var = np.array([est.predict(pts, t)[1][0, 0, 0] for t in leads])
    mean = np.array([est.predict(pts, t)[0][0, 0] for t in leads])
    assert np.all(np.diff(var) > 0)
    rho = np.exp(-0.5 * (leads / tau) ** 2)  # a single direct measurement: analytic posterior
    gain = 0.04 / (0.04 + 1e-8)
    np.testing.assert_allclose(var, 0.04 * (1 - gain * rho**2), rtol=1e-6)
    np.testing.assert_allclose(mean, 0.2 * gain * rho, rtol=1e-9)


def tidal_dives(amp_mps: float, omega_radps: float, steady_mps=(0.0, 0.0), n: int = 10) -> list[Cycle]:
    """3 h dives at 1 m/s in random directions in u(t) = (A cos(omega t) + u0, v0): each drift is
    the analytic integral of the current over its dive, plus 5 m of GPS noise."""
    rng = np.random.default_rng(3)
    cycles, t0, x0 = [], 0.0, np.zeros(2)
    for _ in range(n):
        dur = 3 * HOUR
        t = np.linspace(t0, t0 + dur, 200)
        heading = rng.uniform(0, 2 * math.pi)
        dr = x0 + np.outer(t - t0, [math.cos(heading), math.sin(heading)])
        tide = amp_mps / omega_radps * (math.sin(omega_radps * (t0 + dur)) - math.sin(omega_radps * t0))
        fix = dr[-1] + [tide + steady_mps[0] * dur, steady_mps[1] * dur] + rng.normal(0, 5.0, size=2)
        cycles.append(Cycle(t, dr, fix, 5.0, 5.0))
        t0, x0 = t0 + dur + 600.0, fix
    return cycles


def test_oscillating_current_drift_integral_and_phase_forecast():
    """A uniform M2 tidal current u(t) = A cos(omega t): a dive's drift is its analytic integral,
    and after a day of drifts the estimator forecasts the next dive's drift with the right phase."""
    amp, omega = 0.15, 2 * math.pi / (12.42 * HOUR)
    cycles = tidal_dives(amp, omega)
    static = CurrentEstimator(length_m=100e3, var_mps2=0.05, learn_every=0)
    tidal = CurrentEstimator(constituents=("M2",), length_m=100e3, var_mps2=1e-4,
                             tide_var_mps2=0.02, learn_every=0)
    errs = {"static": [], "tidal": []}
    for i, c in enumerate(cycles):
        for name, est in (("static", static), ("tidal", tidal)):
            r = est.add_cycle(c)
            if i >= 6:
                errs[name].append(np.hypot(*(r.predicted_drift_en_m - c.drift_en_m)))
    drift_scale = amp / omega
    assert np.mean(errs["tidal"]) < 0.15 * drift_scale
    assert np.mean(errs["tidal"]) < 0.3 * np.mean(errs["static"])
    t = cycles[-1].surface_time_s + 2 * HOUR
    w = tidal.predict([[0.0, 0.0]], t)[0][0]
    assert abs(w[0] - amp * math.cos(omega * t)) < 0.03


def test_absent_constituents_shrink_to_nothing():
    _, cycles = gyre_cycles(8)
    est = CurrentEstimator(constituents=("M2", "K1"), tide_var_mps2=1e-3, learn_every=0)
    for sc in cycles:
        est.add_cycle(sc.cycle)
    h = est.learn_hyperparameters()
    for c in ("M2", "K1"):
        assert math.sqrt(h[f"{c}_var_mps2"]) < 0.01, h  # < 1 cm/s of a tide that is not there


def test_a_present_tide_is_found_within_five_dives_with_the_default_priors():
    """A uniform M2 current of 0.15 m/s beside a steady one, 3 h dives in random directions: the
    default space-time prior (every constituent centred at 1 cm/s) learns the tide from the
    drifts of five dives, and forecasts the next dives' drifts (analytic integrals) to a tenth
    of the tide's own drift scale."""
    amp, omega = 0.15, 2 * math.pi / (12.42 * HOUR)
    cycles = tidal_dives(amp, omega, steady_mps=(0.05, 0.02))
    est = CurrentEstimator(time_model="se", constituents=("M2", "S2", "K1", "O1", "inertial"),
                           latitude_deg=43.0)
    errors = []
    for i, c in enumerate(cycles):
        r = est.add_cycle(c)
        if i == 4:
            assert math.sqrt(est.hyperparameters_["M2_var_mps2"]) > 0.03, est.hyperparameters_
        if i >= 5:
            errors.append(np.hypot(*(r.predicted_drift_en_m - c.drift_en_m)))
    assert np.mean(errors) < 0.1 * amp / omega, errors


def test_inertial_period():
    # half a sidereal day (23.934 h) over sin(latitude): 17.5 h at 43 degrees
    assert inertial_period_s(43.0) / HOUR == pytest.approx(0.5 * 23.9345 / math.sin(math.radians(43.0)), rel=1e-4)
    assert inertial_period_s(-43.0) == inertial_period_s(43.0)
    est = CurrentEstimator(constituents=("inertial",))   # the latitude may come later (the frame origin) ...
    with pytest.raises(ValueError, match="latitude_deg"):  # ... but not never
        est.predict(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="unknown constituent"):
        CurrentEstimator(constituents=("M4",))
    with pytest.raises(ValueError, match="unknown time_model"):
        CurrentEstimator(time_model="ar1")


def with_wrong_speed(sc_cycle: Cycle, scale: float) -> Cycle:
    """The same dive dead-reckoned with a speed `scale` times too small (DR shrunk about its start)."""
    dr = sc_cycle.dr_en_m
    return Cycle(sc_cycle.time_s, dr[0] + (dr - dr[0]) / scale, sc_cycle.fix_en_m, sc_cycle.start_std_m, sc_cycle.fix_std_m)


def test_speed_scale_and_current_are_recovered_from_four_dives_in_four_directions():
    flow = UniformFlow(0.3 * math.cos(0.6), 0.3 * math.sin(0.6))
    true_scale = 1.3
    # N, W, E, S legs of 10 km: the simulator flies at the true speed; DR assumes 1 m/s
    start = np.zeros(2)
    route = np.array([[0.0, 10e3], [-10e3, 10e3], [0.0, 10e3], [0.0, 0.0]])
    sims = run_route(flow, route, start, 4, VehicleConfig(speed_mps=true_scale, gps_std_m=5.0), seed=7)
    cycles = [with_wrong_speed(sc.cycle, true_scale) for sc in sims]
    est = CurrentEstimator(learn_speed_scale=True, length_m=100e3, var_mps2=0.1, learn_every=0)
    plain = CurrentEstimator(length_m=100e3, var_mps2=0.1, learn_every=0)
    for c in cycles:
        est.add_cycle(c)
        plain.add_cycle(c)
    est.refine()
    probe = np.array([[0.0, 5e3], [-5e3, 10e3]])
    err = np.hypot(*(est.predict(probe)[0] - flow.velocity(probe)).T).max()
    assert err < 0.05
    assert abs(est.speed_scale_ - true_scale) < 0.05 * true_scale
    assert 0 < est.speed_scale_std_ < 0.1
    assert abs(est.heading_bias_rad_) < 3 * est.heading_bias_std_rad_
    assert est.hyperparameters_["speed_scale"] == est.speed_scale_
    # without the speed scale the same drifts give a worse field
    assert np.hypot(*(plain.predict(probe)[0] - flow.velocity(probe)).T).max() > 2 * err


def test_a_heading_bias_is_recovered_with_the_speed_scale():
    """DR whose course is turned 4 degrees clockwise of the true one and whose speed is 30 % low:
    both errors come back from four dives in four directions, within their stated uncertainty."""
    flow = UniformFlow(0.3 * math.cos(0.6), 0.3 * math.sin(0.6))
    true_scale, true_bias = 1.3, math.radians(4.0)
    route = np.array([[0.0, 10e3], [-10e3, 10e3], [0.0, 10e3], [0.0, 0.0]])
    sims = run_route(flow, route, np.zeros(2), 4, VehicleConfig(speed_mps=true_scale, gps_std_m=5.0), seed=7)
    c, s_ = math.cos(-true_bias), math.sin(-true_bias)
    turn = np.array([[c, -s_], [s_, c]])
    est = CurrentEstimator(learn_speed_scale=True, length_m=100e3, var_mps2=0.1, learn_every=0)
    for sc in sims:
        slow = with_wrong_speed(sc.cycle, true_scale)
        dr = slow.dr_en_m[0] + (slow.dr_en_m - slow.dr_en_m[0]) @ turn.T   # DR course = true course - bias
        est.add_cycle(Cycle(slow.time_s, dr, slow.fix_en_m, slow.start_std_m, slow.fix_std_m))
    est.refine()
    assert abs(est.heading_bias_rad_ - true_bias) < max(0.01, 3 * est.heading_bias_std_rad_), est.hyperparameters_
    assert est.heading_bias_std_rad_ < 0.02
    assert abs(est.speed_scale_ - true_scale) < 0.05 * true_scale
    probe = np.array([[0.0, 5e3], [-5e3, 10e3]])
    assert np.hypot(*(est.predict(probe)[0] - flow.velocity(probe)).T).max() < 0.05


def test_refine_in_space_time_brings_every_track_to_the_truth_in_a_tide():
    """Batch EM with the time model: in a gyre with a 0.15 m/s M2 tide the first dives' tracks
    were solved knowing no tide (errors over 700 m); re-solved jointly with every drift, each
    dive's corrected track lies within 200 m of the simulator's true path. The static model's
    refinement cannot, since no static field carries the tide."""
    flow = WithTide(DoubleGyre(0.3, 100e3, 0.7, (20e3, -15e3)), TidalEllipse(0.15, ("M2",)))
    route = square_route(25e3, (3e3, -2e3))
    cycles = run_route(flow, np.roll(route, -1, axis=0), route[0], 6, VehicleConfig(gps_std_m=10.0), seed=4)

    def track_errors_m(est):
        out = []
        for sc, r in zip(cycles, est.results_):
            t = sc.cycle.time_s
            tb = t[0] + np.concatenate([[0], np.cumsum(r.segment_dt_s)])
            truth = np.column_stack([np.interp(tb, t, sc.true_en_m[:, i]) for i in range(2)])
            out.append(np.max(np.hypot(*(r.trajectory_en_m - truth).T)))
        return np.array(out)

    timed = CurrentEstimator(time_model="se", constituents=("M2",), tide_var_mps2=0.01,
                             length_m=50e3, var_mps2=0.05, learn_every=0)
    static = CurrentEstimator(length_m=50e3, var_mps2=0.05, learn_every=0)
    for sc in cycles:
        timed.add_cycle(sc.cycle)
        static.add_cycle(sc.cycle)
    assert np.all(track_errors_m(timed)[:2] > 700.0)
    timed.refine()
    static.refine()
    assert np.all(track_errors_m(timed) < 200.0), track_errors_m(timed)
    assert np.all(track_errors_m(static) > 500.0), track_errors_m(static)


def test_predict_drift_matches_the_cycle_forecast():
    _, cycles = gyre_cycles(4)
    est = CurrentEstimator(time_model="se", learn_every=0)
    for sc in cycles[:3]:
        est.add_cycle(sc.cycle)
    c = cycles[3].cycle
    mean, cov = est.predict_drift(c.time_s, c.dr_en_m)
    r = est.add_cycle(c)
    np.testing.assert_allclose(mean, r.predicted_drift_en_m, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


@pytest.mark.parametrize("kernel, names", [("standard", {"length_m", "var_mps2"}),
                                           ("helmholtz", {"div_free_length_m", "curl_free_var_mps2"})])
def test_standard_and_helmholtz_get_the_same_time_factor(kernel, names):
    _, cycles = gyre_cycles(2)
    est = CurrentEstimator(kernel=kernel, time_model="se", tau_s=6 * HOUR, learn_every=0)
    for sc in cycles:
        est.add_cycle(sc.cycle)
    assert names | {"tau_s"} <= set(est.hyperparameters_)
    p = np.array([[0.0, 0.0]])
    t = cycles[-1].cycle.surface_time_s
    static = CurrentEstimator(kernel=kernel, learn_every=0)
    prior = static.predict(p)[1][0]
    # far in the future the estimate returns to the prior (the same as a static estimator's prior)
    np.testing.assert_allclose(est.predict(p, t + 30 * 86400.0)[1][0], prior, rtol=1e-9)
    assert np.trace(est.predict(p, t)[1][0]) < 0.9 * np.trace(prior)  # the dives inform the present


def test_grouped_oscillating_terms_equal_the_sum_of_their_covariances():
    terms = [SpaceTime(Incompressible(15e3, 0.1), TimeSE(9 * HOUR))] + [
        SpaceTime(Incompressible(300e3, v, fixed=("length_m",)), Oscillation(p * HOUR, 10 * 86400.0), label=n)
        for n, p, v in (("M2", 12.42, 0.02), ("K1", 23.93, 0.005), ("inertial", 17.5, 0.01))]
    total = Sum(tuple(terms))
    rng = np.random.default_rng(8)
    a = np.column_stack([rng.uniform(-50e3, 50e3, size=(7, 2)), 1e6 + rng.uniform(0, 3 * 86400.0, size=7)])
    b = np.column_stack([rng.uniform(-50e3, 50e3, size=(5, 2)), 1e6 + rng.uniform(0, 3 * 86400.0, size=5)])
    expected = sum(t.cov(a, b) for t in terms)
    np.testing.assert_allclose(total.cov(a, b), expected, rtol=1e-10, atol=1e-14)


def _incompressible_by_hand(a, b, length_m, var_mps2):
    """(Na, Nb, 2, 2) covariance of w from an SE streamfunction, from the formula."""
    de = a[:, None, 0] - b[None, :, 0]
    dn = a[:, None, 1] - b[None, :, 1]
    e = var_mps2 * np.exp(-(de**2 + dn**2) / (2 * length_m**2))
    out = np.empty(de.shape + (2, 2))
    out[..., 0, 0] = e * (1 - dn**2 / length_m**2)
    out[..., 1, 1] = e * (1 - de**2 / length_m**2)
    out[..., 0, 1] = out[..., 1, 0] = e * de * dn / length_m**2
    return out


def test_cross_covariance_at_moving_points_matches_the_formula_across_blocks_and_repeated_times():
    """EM evaluates one set of times at moving positions: what is kept between calls, and the
    blocks of old nodes whose SE factor underflows, must give the formula's numbers."""
    rng = np.random.default_rng(3)
    tau, l_main, l_tide, period, tau_tide = 6 * HOUR, 20e3, 250e3, 12.42 * HOUR, 5 * 86400.0
    kernel = Sum((SpaceTime(Incompressible(l_main, 0.05), TimeSE(tau)),
                  SpaceTime(Incompressible(l_tide, 0.01, label="tide"), Oscillation(period, tau_tide), label="M2")))
    gp = FunctionalGP(kernel, DriftNoise())
    times = np.sort(rng.uniform(0, 60 * 86400.0, size=400))   # 60 days: most nodes > 38 tau from the points
    nodes_all, weights_all = [], []
    for t in times:
        nodes = np.column_stack([rng.uniform(-20e3, 20e3, size=(4, 2)), t + rng.uniform(0, 3 * HOUR, size=4)])
        weights = rng.uniform(500, 3000, size=4)
        gp.add(nodes, weights, rng.normal(0, 300, size=2), fixed_var_m2=(50.0, 50.0), features=(weights.sum(), 0.0, 0.0, 0.0))
        nodes_all.append(nodes)
        weights_all.append(weights)
    t_pts = times[-1] + np.linspace(0, 4 * HOUR, 40)
    for step in range(3):      # the same times, positions moved as an EM iteration would
        xy = np.column_stack([np.linspace(-5e3, 5e3, 40), np.linspace(2e3, -3e3, 40)]) + 400.0 * step
        pts = np.column_stack([xy, t_pts])
        got = gp.cross(pts)
        want = np.zeros_like(got)
        dt_tide = lambda a, b: a[:, None, 2] - b[None, :, 2]  # noqa: E731
        for i, (nodes, weights) in enumerate(zip(nodes_all, weights_all)):
            dt = dt_tide(pts, nodes)
            k = (_incompressible_by_hand(pts, nodes, l_main, 0.05) * np.exp(-dt**2 / (2 * tau**2))[..., None, None]
                 + _incompressible_by_hand(pts, nodes, l_tide, 0.01)
                 * (np.cos(2 * np.pi * dt / period) * np.exp(-dt**2 / (2 * tau_tide**2)))[..., None, None])
            block = np.einsum("pqab,q->pab", k, weights)
            want[:, 2 * i:2 * i + 2] = block.reshape(-1, 2)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())


def test_a_steady_part_beside_the_evolving_one():
    """With tau -> inf the steady and evolving parts (same length scale) are one static field of
    the summed variance; at finite tau the estimate stays divergence-free at every instant."""
    _, cycles = gyre_cycles(4)
    static = CurrentEstimator(var_mps2=0.3, learn_every=0)
    both = CurrentEstimator(time_model="se", tau_s=math.inf, var_mps2=0.2, steady_var_mps2=0.1,
                            learn_every=0)
    probe = np.random.default_rng(0).uniform(-20e3, 20e3, size=(7, 2))
    for sc in cycles:
        a, b = static.add_cycle(sc.cycle), both.add_cycle(sc.cycle)
        np.testing.assert_allclose(a.current_en_mps, b.current_en_mps, rtol=1e-9, atol=1e-12)
    for t in (None, 1e7):
        for x, y in zip(static.predict(probe, t), both.predict(probe, t)):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-14)
    evolving = CurrentEstimator(time_model="se", tau_s=6 * HOUR, steady_var_mps2=0.1, learn_every=0)
    for sc in cycles:
        evolving.add_cycle(sc.cycle)
    assert {"steady_length_m", "steady_var_mps2", "length_m", "var_mps2", "tau_s"} <= set(evolving.hyperparameters_)
    grid = np.random.default_rng(1).uniform(-15e3, 15e3, size=(30, 2))
    t_end = cycles[-1].cycle.surface_time_s
    for t in (cycles[0].cycle.dive_time_s, t_end, t_end + 12 * HOUR):
        f = lambda x: evolving.predict(x, t)[0]  # noqa: E731
        assert np.abs(divergence_fd(f, grid)).mean() / np.abs(vorticity_fd(f, grid)).mean() < 1e-6
    # long after the data only the steady part is left: the estimate tends to the steady part's
    far = evolving.predict(grid, t_end + 30 * 86400.0)[0]
    assert np.sqrt(np.mean(far**2)) > 0.2 * np.sqrt(np.mean(evolving.predict(grid, t_end)[0] ** 2))
    plain = CurrentEstimator(time_model="se", tau_s=6 * HOUR, learn_every=0)
    for sc in cycles:
        plain.add_cycle(sc.cycle)
    assert np.abs(plain.predict(grid, t_end + 30 * 86400.0)[0]).max() < 1e-12   # without it: nothing left
    h = evolving.learn_hyperparameters()
    assert all(np.isfinite(v) and v > 0 for v in h.values())
    with pytest.raises(ValueError, match="steady_var_mps2"):
        CurrentEstimator(steady_var_mps2=0.1)
    with pytest.raises(ValueError, match="steady_var_mps2"):
        CurrentEstimator(time_model="se", steady_var_mps2=-1.0)
