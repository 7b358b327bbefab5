"""Time-varying flows against independent truth: finite differences in space at several times,
the analytic steady limit and dividing line of the double gyre, analytic integrals of tidal and
inertial currents along a drifting vehicle's path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.__main__ import build_parser, config_from_args
from sim.config import SimConfig, make_flow
from sim.flow_catalog import flow_from_name
from sim.flows import DoubleGyre, GaussianEddy, UniformFlow
from sim.unsteady import (TIDAL_PERIODS_S, DriftingEddy, InertialOscillation, TidalEllipse,
                          UnsteadyDoubleGyre, WithTide, with_tide)
from sim.vehicle import Vehicle, VehicleConfig

HOUR = 3600.0
FLOWS = [
    UnsteadyDoubleGyre(0.3, length_m=100e3, epsilon=0.25, period_s=2 * 86400.0, offset_en_m=(-35e3, -40e3)),
    UnsteadyDoubleGyre(-0.2, length_m=40e3, epsilon=0.1, period_s=12 * HOUR),
    UnsteadyDoubleGyre(0.3, length_m=50e3, offset_en_m=(-20e3, 10e3), rotation_rad=0.7, phase_rad=2.0),
    TidalEllipse(0.3, ("M2", "S2", "K1"), minor_ratio=0.3, direction_deg=40.0),
    TidalEllipse(0.3, ("M2", "K1"), minor_ratio=0.3, direction_deg=40.0, phase_deg=75.0),
    InertialOscillation(0.15, latitude_deg=43.0),
    DriftingEddy((1e3, -2e3), 15e3, 0.4, (-0.05, 0.02)),
    WithTide(DoubleGyre(0.3), TidalEllipse(0.2)),
]
TIMES = [0.0, 3.7 * HOUR, 11.0 * HOUR, 30.0 * HOUR]


def _points(n=200, seed=5):
    return np.random.default_rng(seed).uniform(-60e3, 60e3, size=(n, 2))


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: type(f).__name__)
@pytest.mark.parametrize("t", TIMES)
def test_velocity_is_perp_gradient_and_divergence_free_at_every_instant(flow, t):
    p = _points()
    h = 1.0
    de, dn = np.array([h, 0.0]), np.array([0.0, h])
    psi = flow.streamfunction
    expected = np.column_stack([(psi(p + dn, t) - psi(p - dn, t)) / (2 * h),
                                -(psi(p + de, t) - psi(p - de, t)) / (2 * h)])
    w = flow.velocity(p, t)
    scale = np.max(np.abs(w)) + 1e-12
    assert np.max(np.abs(w - expected)) < 1e-6 * scale + 1e-9
    div = ((flow(p + de, t)[:, 0] - flow(p - de, t)[:, 0])
           + (flow(p + dn, t)[:, 1] - flow(p - dn, t)[:, 1])) / (2 * h)
    assert np.max(np.abs(div)) < 1e-9 * scale + 1e-12
    scalar = np.array([flow.velocity_at(float(e), float(n), t) for e, n in p])
    np.testing.assert_allclose(scalar, w, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: type(f).__name__)
def test_fields_do_change_in_time(flow):
    p = _points(50)
    assert not flow.steady
    assert np.max(np.abs(flow(p, 0.0) - flow(p, 5.0 * HOUR))) > 1e-3


def test_unsteady_gyre_is_the_steady_gyre_when_the_sway_vanishes_and_is_periodic():
    g = UnsteadyDoubleGyre(0.3, length_m=100e3, epsilon=0.25, period_s=48 * HOUR, offset_en_m=(-35e3, -40e3))
    steady = DoubleGyre(0.3, length_m=100e3, offset_en_m=(-35e3, -40e3))
    p = _points()
    for t in (0.0, 24 * HOUR, 48 * HOUR):          # sin(ωt) = 0
        np.testing.assert_allclose(g(p, t), steady(p), atol=1e-12)
    np.testing.assert_allclose(g(p, 7 * HOUR), g(p, 55 * HOUR), atol=1e-12)
    assert np.max(np.abs(UnsteadyDoubleGyre(0.3, epsilon=0.0)(p, 7 * HOUR) - DoubleGyre(0.3)(p))) < 1e-12


def test_unsteady_gyre_dividing_line_sways_as_shadden_et_al():
    """No flow crosses the line f(x, t) = 1; at a quarter period it sits at the root of
    εx² + (1 − 2ε)x − 1 = 0, x* = 1.2361 L for ε = 0.25 (worked by hand)."""
    L, eps = 100e3, 0.25
    g = UnsteadyDoubleGyre(0.3, length_m=L, epsilon=eps, period_s=48 * HOUR)
    x_star = (-(1 - 2 * eps) + math.sqrt((1 - 2 * eps) ** 2 + 4 * eps)) / (2 * eps)
    assert x_star == pytest.approx(1.2361, abs=1e-4)
    y = np.linspace(0.05, 0.95, 19) * L
    line = np.column_stack([np.full_like(y, x_star * L), y])
    assert np.max(np.abs(g(line, 12 * HOUR)[:, 0])) < 1e-12            # quarter period: a = +ε
    assert np.max(np.abs(g(line, 0.0)[:, 0])) > 0.1                     # not at t = 0 ...
    line0 = np.column_stack([np.full_like(y, L), y])
    assert np.max(np.abs(g(line0, 0.0)[:, 0])) < 1e-12                  # ... where it is at x = L


def test_a_rotated_unsteady_gyre_is_the_steady_rotated_gyre_at_zero_sway_and_phase_shifts_time():
    """The rotation is sim.flows.DoubleGyre's (the two agree whenever the sway is zero), and a
    phase is the same sway at a shifted time."""
    kw = dict(length_m=60e3, offset_en_m=(-20e3, 10e3), rotation_rad=0.7)
    period, phase = 48 * HOUR, 1.1
    g = UnsteadyDoubleGyre(0.3, period_s=period, phase_rad=phase, **kw)
    steady = DoubleGyre(0.3, **kw)
    p = _points()
    t_zero = -phase / (2 * math.pi) * period + period       # sin(ωt + phase) = 0
    np.testing.assert_allclose(g(p, t_zero), steady(p), atol=1e-12)
    plain = UnsteadyDoubleGyre(0.3, period_s=period, **kw)
    np.testing.assert_allclose(g(p, 5 * HOUR), plain(p, 5 * HOUR + phase / (2 * math.pi) * period), atol=1e-12)


def test_a_tidal_phase_lag_is_a_delay_of_each_constituent():
    lagged = TidalEllipse(0.3, ("M2",), 0.4, 25.0, phase_deg=90.0)
    plain = TidalEllipse(0.3, ("M2",), 0.4, 25.0)
    quarter = TIDAL_PERIODS_S["M2"] / 4
    for t in (0.0, 2 * HOUR, 9 * HOUR):
        assert lagged.current(t + quarter) == pytest.approx(plain.current(t), abs=1e-12)


def _drift(flow, duration_s, dt_s=60.0, t0=0.0):
    """A vehicle at rest in the water: its true displacement over duration_s (RK4 in time)."""
    v = Vehicle(flow, (0.0, 0.0), VehicleConfig(dt_s=dt_s), rng=0, time_s=t0)
    for _ in range(int(round(duration_s / dt_s))):
        v.step(dt_s, (0.0, 0.0))
    return v.true_en_m


def test_tidal_drift_is_the_analytic_integral():
    tide = TidalEllipse(0.4, ("M2", "K1"), minor_ratio=0.5, direction_deg=30.0)
    T = 7.3 * HOUR
    major = np.array([math.sin(math.radians(30)), math.cos(math.radians(30))])
    minor = 0.5 * np.array([-major[1], major[0]])
    expected = np.zeros(2)
    for name, rel in (("M2", 1.0), ("K1", 0.5305 / 0.9081)):
        w = 2 * math.pi / TIDAL_PERIODS_S[name]
        a = 0.4 * rel
        expected += a * (math.sin(w * T) / w * major + (1 - math.cos(w * T)) / w * minor)
    np.testing.assert_allclose(_drift(tide, T), expected, atol=1e-6)
    # one M2 period of a pure M2 tide brings a drifter back
    assert np.linalg.norm(_drift(TidalEllipse(0.4), TIDAL_PERIODS_S["M2"], dt_s=TIDAL_PERIODS_S["M2"] / 745)) < 1e-6


def test_inertial_oscillation_period_sense_and_circle():
    f_north = InertialOscillation(0.2, latitude_deg=43.0, direction_deg=90.0)
    assert f_north.period_s / HOUR == pytest.approx(17.55, abs=0.05)    # 12 h / sin 43° (sidereal)
    q = f_north.period_s / 4
    np.testing.assert_allclose(f_north.current(0.0), (0.2, 0.0), atol=1e-15)    # east ...
    np.testing.assert_allclose(f_north.current(q), (0.0, -0.2), atol=1e-12)     # ... then south: clockwise
    f_south = InertialOscillation(0.2, latitude_deg=-33.8, direction_deg=90.0)
    np.testing.assert_allclose(f_south.current(f_south.period_s / 4), (0.0, 0.2), atol=1e-12)
    # a drifter draws a circle of radius U/|f|: after half a period it is 2U/|f| south of the start
    half = f_north.period_s / 2
    d = _drift(f_north, half, dt_s=half / 600)
    np.testing.assert_allclose(d, (0.0, -2 * 0.2 / f_north.coriolis_radps), atol=1e-3)
    with pytest.raises(ValueError, match="equator"):
        InertialOscillation(0.1, latitude_deg=0.0)


def test_drifting_eddy_moves_with_its_centre():
    e = DriftingEddy((1e3, -2e3), 15e3, 0.4, (-0.05, 0.02))
    still = GaussianEddy((1e3, -2e3), 15e3, 0.4)
    p = _points(50)
    t = 20 * HOUR
    np.testing.assert_allclose(e(p + np.array([-0.05, 0.02]) * t, t), still(p), atol=1e-15)


def test_with_tide_adds_the_tide_and_zero_tide_is_the_base():
    base = UniformFlow(0.1, -0.05)
    assert with_tide(base, 0.0) is base
    f = with_tide(base, 0.2, ("S2",), 0.0, 90.0)
    t = 3 * HOUR
    a = 0.2 * 0.4229 / 0.9081 * math.cos(2 * math.pi * t / (12 * HOUR))
    np.testing.assert_allclose(f.velocity([0.0, 0.0], t)[0], (0.1 + a, -0.05), atol=1e-12)


def test_cli_builds_time_varying_flows_and_tides():
    args = build_parser().parse_args(["--flow", "unsteady-double-gyre", "--flow-period-h", "24",
                                      "--flow-rotation-deg", "30", "--tide-mps", "0.2", "--tide-constituents", "m2,k1"])
    cfg = config_from_args(args)
    flow = make_flow(cfg)
    assert isinstance(flow, WithTide) and flow.tide.constituents == ("M2", "K1")
    assert flow.base.period_s == 24 * HOUR and flow.base.rotation_rad == pytest.approx(math.radians(30))
    inertial = make_flow(SimConfig(flow="inertial", origin_lat_deg=43.0))
    assert inertial.latitude_deg == 43.0
    assert isinstance(flow_from_name("drifting-eddy"), DriftingEddy)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--tide-constituents", "X9"])
    with pytest.raises(ValueError, match="tide_constituents"):
        SimConfig(tide_constituents=("Z0",))


@pytest.mark.parametrize("flow", [UniformFlow(0.2, 0.1), DoubleGyre(0.3), GaussianEddy((0, 0), 1e4, 0.2)],
                         ids=lambda f: type(f).__name__)
def test_steady_flows_take_and_ignore_time(flow):
    p = _points(20)
    assert flow.steady
    np.testing.assert_array_equal(flow(p), flow(p, 5 * HOUR))
    np.testing.assert_array_equal(flow.streamfunction(p), flow.streamfunction(p, 5 * HOUR))
    assert flow.velocity_at(1.0, 2.0) == flow.velocity_at(1.0, 2.0, 5 * HOUR)


def test_vehicle_integrates_a_plain_callable_with_or_without_time():
    tide = TidalEllipse(0.4)
    T = 3 * HOUR
    timed = _drift(lambda p, time_s=0.0: tide.velocity(p, time_s), T)
    np.testing.assert_allclose(timed, _drift(tide, T), atol=1e-9)
    untimed = _drift(lambda p: np.array([[0.1, 0.0]]), T)
    np.testing.assert_allclose(untimed, (0.1 * T, 0.0), atol=1e-9)
