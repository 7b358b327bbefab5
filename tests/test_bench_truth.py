"""The Monte Carlo's truth fields (bench/timeflows.py) against the simulator's own (sim/unsteady.py)
where both describe the same flow, and its dive simulator against an analytic tidal drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import timeflows as bt
from sim import unsteady as su
from sim.flows import DoubleGyre

HOUR = 3600.0
TIMES = (0.0, 5 * HOUR, 17.3 * HOUR, 3 * 86400.0)
POINTS = np.random.default_rng(2).uniform(-60e3, 160e3, size=(50, 2))


@pytest.mark.parametrize("t", TIMES)
def test_shadden_gyre_is_the_simulators(t):
    bench = bt.ShaddenGyre(0.3, 80e3, 0.0, (-20e3, 10e3), epsilon=0.25, period_s=2 * 86400.0)
    sim = su.UnsteadyDoubleGyre(0.3, 80e3, 0.25, 2 * 86400.0, (-20e3, 10e3))
    np.testing.assert_allclose(bench.velocity(POINTS, t), sim.velocity(POINTS, t), rtol=0, atol=1e-12)


@pytest.mark.parametrize("t", TIMES)
def test_tidal_ellipse_and_inertial_oscillation_are_the_simulators(t):
    steady = bt.Steady(DoubleGyre(0.0))
    direction_deg = 30.0    # clockwise from north = 60 degrees anticlockwise from east
    tide = bt.TidalEllipse(steady, 0.2, 0.1, math.radians(90.0 - direction_deg), su.TIDAL_PERIODS_S["M2"], 0.0)
    sim_tide = su.TidalEllipse(0.2, ("M2",), 0.5, direction_deg)
    np.testing.assert_allclose(tide.velocity(POINTS, t), sim_tide.velocity(POINTS, t), rtol=0, atol=1e-12)
    inertial = bt.Inertial(steady, 0.1, 43.0, 0.4)
    sim_inertial = su.InertialOscillation(0.1, 43.0, 90.0 - math.degrees(-0.4))
    np.testing.assert_allclose(inertial.velocity(POINTS, t), sim_inertial.velocity(POINTS, t), rtol=0, atol=1e-12)


@pytest.mark.parametrize("t", TIMES)
def test_drifting_eddy_is_the_simulators(t):
    bench = bt.DriftingEddy((5e3, -3e3), 20e3, 0.3, (-0.05, 0.02))
    sim = su.DriftingEddy((5e3, -3e3), 20e3, 0.3, (-0.05, 0.02))
    np.testing.assert_allclose(bench.velocity(POINTS, t), sim.velocity(POINTS, t), rtol=0, atol=1e-12)


def test_dive_simulator_drift_is_the_analytic_tidal_integral():
    """A uniform tide only: each dive's true drift is the tide's integral over the dive."""
    amp, period = 0.2, su.TIDAL_PERIODS_S["M2"]
    omega = 2 * math.pi / period
    flow = bt.TidalEllipse(bt.Steady(DoubleGyre(0.0)), amp, 0.0, 0.0, period, 0.0)
    route = np.array([[10e3, 0.0], [10e3, 10e3], [0.0, 10e3], [0.0, 0.0]])
    dives = bt.run_route_t(flow, route, np.zeros(2), 4, gps_std_m=0.0, dt_s=30.0)
    for d in dives:
        t0, t1 = d.cycle.time_s[0], d.cycle.time_s[-1]
        expected = amp / omega * (math.sin(omega * t1) - math.sin(omega * t0))
        assert d.true_drift_en_m == pytest.approx([expected, 0.0], abs=0.05)
