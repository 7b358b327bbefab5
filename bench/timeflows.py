"""Time-varying truth fields and a dive simulator in them, for the Monte Carlo scenarios.

Small analytic flows with `velocity(points_en_m, time_s) -> (N, 2)`, each the curl of a
streamfunction (a uniform current is too: psi = u n - v e), so every field is divergence-free:

- `Steady(flow)`: any static `sim.flows` flow, unchanged in time.
- `ShaddenGyre`: the time-dependent double gyre of Shadden, Lekien & Marsden (2005),
  psi = A sin(pi f(x, t)) sin(pi y), f = eps sin(om t) x^2 + (1 - 2 eps sin(om t)) x, with
  (x, y) = R(-theta)(p - offset) / L (one gyre per L x L cell, x in [0, 2]), A = U L / pi.
- `TidalEllipse(base, ...)`: a uniform tidal current tracing an ellipse, added to a flow.
- `Inertial(base, ...)`: a uniform inertial oscillation, clockwise in the northern hemisphere
  at f = 2 Omega sin(lat), added to a flow.
- `DriftingEddy`: a Gaussian eddy whose centre moves at a constant velocity.

`run_route_t` flies the Monte Carlo's dives in such a field: steer by dead reckoning at
the through-water speed towards each waypoint, surface when DR is within the accept radius,
RK4 in time, a noisy GPS fix restarts DR.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.records import Cycle

OMEGA_EARTH_RADPS = 7.2921e-5
M2_PERIOD_S = 12.42 * 3600.0
K1_PERIOD_S = 23.93 * 3600.0


def _pts(p) -> np.ndarray:
    return np.asarray(p, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class Steady:
    flow: object

    def velocity(self, points_en_m, time_s: float) -> np.ndarray:
        return self.flow.velocity(_pts(points_en_m))


@dataclass(frozen=True)
class ShaddenGyre:
    peak_speed_mps: float
    length_m: float = 100e3
    rotation_rad: float = 0.0
    offset_en_m: tuple = (0.0, 0.0)
    epsilon: float = 0.25
    period_s: float = 2 * 86400.0
    phase_rad: float = 0.0

    def velocity(self, points_en_m, time_s: float) -> np.ndarray:
        p = _pts(points_en_m) - np.asarray(self.offset_en_m)
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        x = (c * p[:, 0] + s * p[:, 1]) / self.length_m
        y = (-s * p[:, 0] + c * p[:, 1]) / self.length_m
        st = math.sin(2 * math.pi * time_s / self.period_s + self.phase_rad)
        a, b = self.epsilon * st, 1.0 - 2.0 * self.epsilon * st
        f = a * x * x + b * x
        dfdx = 2.0 * a * x + b
        u = self.peak_speed_mps  # A pi / L
        wu = u * np.sin(math.pi * f) * np.cos(math.pi * y)            # d psi / d y
        wv = -u * np.cos(math.pi * f) * np.sin(math.pi * y) * dfdx    # -d psi / d x
        return np.column_stack([c * wu - s * wv, s * wu + c * wv])


@dataclass(frozen=True)
class TidalEllipse:
    base: object
    major_mps: float = 0.15
    minor_mps: float = 0.05
    inclination_rad: float = 0.0
    period_s: float = M2_PERIOD_S
    phase_rad: float = 0.0

    def velocity(self, points_en_m, time_s: float) -> np.ndarray:
        ph = 2 * math.pi * time_s / self.period_s - self.phase_rad
        c, s = math.cos(self.inclination_rad), math.sin(self.inclination_rad)
        a, b = self.major_mps * math.cos(ph), self.minor_mps * math.sin(ph)
        return self.base.velocity(points_en_m, time_s) + np.array([c * a - s * b, s * a + c * b])


@dataclass(frozen=True)
class Inertial:
    base: object
    speed_mps: float = 0.1
    latitude_deg: float = 43.0
    phase_rad: float = 0.0

    def velocity(self, points_en_m, time_s: float) -> np.ndarray:
        f = 2 * OMEGA_EARTH_RADPS * math.sin(math.radians(self.latitude_deg))
        ph = f * time_s + self.phase_rad  # clockwise for f > 0
        return self.base.velocity(points_en_m, time_s) + self.speed_mps * np.array([math.cos(ph), -math.sin(ph)])


@dataclass(frozen=True)
class DriftingEddy:
    center_en_m: tuple
    radius_m: float
    peak_speed_mps: float
    drift_en_mps: tuple = (0.05, 0.0)

    def velocity(self, points_en_m, time_s: float) -> np.ndarray:
        p = _pts(points_en_m)
        ce = self.center_en_m[0] + self.drift_en_mps[0] * time_s
        cn = self.center_en_m[1] + self.drift_en_mps[1] * time_s
        de, dn = p[:, 0] - ce, p[:, 1] - cn
        r2 = 1.0 / self.radius_m**2
        g = -self.peak_speed_mps * self.radius_m * math.exp(0.5) * r2 * np.exp(-0.5 * (de * de + dn * dn) * r2)
        return np.column_stack([g * dn, -g * de])


@dataclass(frozen=True)
class TimedCycle:
    cycle: Cycle
    true_en_m: np.ndarray
    true_drift_en_m: np.ndarray  # true end minus where DR would end had it started at the true start


def run_route_t(flow, route_en_m, start_en_m, n_cycles: int, speed_mps: float = 1.0, accept_radius_m: float = 100.0,
                gps_std_m: float = 10.0, dt_s: float = 60.0, seed: int = 0, start_time_s: float = 0.0) -> list[TimedCycle]:
    """Dives over the route's waypoints in order (looped) in a time-varying flow."""
    rng = np.random.default_rng(seed)
    route = np.asarray(route_en_m, dtype=np.float64)
    true = np.asarray(start_en_m, dtype=np.float64).copy()
    t = float(start_time_s)
    fix = true + rng.normal(0.0, gps_std_m, 2)
    out = []

    def vel(x, tt):
        return flow.velocity(x, tt)[0]

    for k in range(n_cycles):
        aim = route[k % len(route)]
        d = aim - fix
        dist = float(np.hypot(*d))
        duration = max(dist - accept_radius_m, 0.0) / speed_mps
        v = speed_mps * d / dist
        n = max(1, int(math.ceil(duration / dt_s)))
        h = duration / n
        times = t + h * np.arange(n + 1)
        truth = [true.copy()]
        x = true.copy()
        for i in range(n):
            ti = times[i]
            k1 = v + vel(x, ti)
            k2 = v + vel(x + 0.5 * h * k1, ti + 0.5 * h)
            k3 = v + vel(x + 0.5 * h * k2, ti + 0.5 * h)
            k4 = v + vel(x + h * k3, ti + h)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            truth.append(x.copy())
        truth = np.array(truth)
        dr = fix + (times - t)[:, None] * v
        new_fix = truth[-1] + rng.normal(0.0, gps_std_m, 2)
        cycle = Cycle(times, dr, new_fix, gps_std_m, gps_std_m)
        out.append(TimedCycle(cycle, truth, (truth[-1] - truth[0]) - (dr[-1] - dr[0])))
        true, fix, t = truth[-1], new_fix, float(times[-1])
    return out
