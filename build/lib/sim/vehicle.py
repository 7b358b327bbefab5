"""The paper's vehicle (method.md eqs. 1–3): true motion in a current, dead reckoning without it.

Truth x' = v + w(x), integrated by RK4 with the water-relative velocity v constant over a
step; dead reckoning xhat' = v, restarted from each surfacing GPS fix. A leg steers from the
DR position straight at an aim point, so DR moves on a straight line and v is constant for
the whole leg; the vehicle surfaces the moment DR comes within `accept_radius_m` of the aim
(the crossing time is solved exactly, so the last step is shortened).

`Vehicle` is the stepwise model (for a simulated autopilot); `run_route` flies a whole route
and returns what an estimator sees (`Cycle`) plus the ground truth (`SimCycle`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from agent.core.records import Cycle

_ARRIVE_TOL_M = 1e-6  # rounding slack on the surfacing test: DR lands on the circle by construction


@dataclass(frozen=True)
class VehicleConfig:
    speed_mps: float = 1.0  # through-water speed
    accept_radius_m: float = 100.0  # surface when DR is within this of the aim point
    gps_std_m: float = 10.0  # σ per axis of a surface fix
    dt_s: float = 10.0  # RK4 step and DR sample spacing
    max_leg_s: float = 5 * 86400.0  # a leg that never arrives ends here (safety)

    def __post_init__(self) -> None:
        for name in ("speed_mps", "accept_radius_m", "gps_std_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"VehicleConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("dt_s", "max_leg_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"VehicleConfig.{name} must be finite and > 0, got {value!r}")


def _scalar_velocity(flow) -> Callable[[float, float], tuple[float, float]]:
    """The flow as f(east, north) -> (we, wn) on floats; falls back to flow((2,)) for plain callables."""
    fast = getattr(flow, "velocity_at", None)
    if fast is not None:
        return fast

    def slow(e: float, n: float) -> tuple[float, float]:
        w = np.asarray(flow(np.array([e, n])), dtype=np.float64).reshape(-1)
        return float(w[0]), float(w[1])

    return slow


def _rk4(vel, e: float, n: float, ve: float, vn: float, h: float) -> tuple[float, float]:
    """One RK4 step of x' = v + w(x) with v held constant."""
    we, wn = vel(e, n)
    k1e, k1n = ve + we, vn + wn
    we, wn = vel(e + 0.5 * h * k1e, n + 0.5 * h * k1n)
    k2e, k2n = ve + we, vn + wn
    we, wn = vel(e + 0.5 * h * k2e, n + 0.5 * h * k2n)
    k3e, k3n = ve + we, vn + wn
    we, wn = vel(e + h * k3e, n + h * k3n)
    k4e, k4n = ve + we, vn + wn
    s = h / 6.0
    return e + s * (k1e + 2.0 * (k2e + k3e) + k4e), n + s * (k1n + 2.0 * (k2n + k3n) + k4n)


class Vehicle:
    """Stepwise kinematics: truth x' = v + w(x) (RK4, v constant over a step); DR xhat' = v.

    `rng` is a numpy Generator or a seed (None: fresh OS entropy, as numpy does). DR starts
    at the true position; call `reset_dr(gps_fix())` to start it from a fix as a real dive does.
    """

    def __init__(self, flow, start_en_m, config: VehicleConfig = VehicleConfig(), rng=None,
                 time_s: float = 0.0) -> None:
        start = np.asarray(start_en_m, dtype=np.float64).reshape(-1)
        if start.shape != (2,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start_en_m must be two finite numbers, got {start_en_m!r}")
        self.flow = flow
        self.config = config
        self.rng = np.random.default_rng(rng)
        self.time_s = float(time_s)
        self._vel = _scalar_velocity(flow)
        self._true = (float(start[0]), float(start[1]))
        self._dr = self._true

    @property
    def true_en_m(self) -> np.ndarray:
        return np.array(self._true)

    @property
    def dr_en_m(self) -> np.ndarray:
        return np.array(self._dr)

    def _aim_offset(self, aim_en_m) -> tuple[float, float, float]:
        aim = np.asarray(aim_en_m, dtype=np.float64).reshape(-1)
        if aim.shape != (2,) or not np.all(np.isfinite(aim)):
            raise ValueError(f"aim_en_m must be two finite numbers, got {aim_en_m!r}")
        de, dn = float(aim[0]) - self._dr[0], float(aim[1]) - self._dr[1]
        return de, dn, math.hypot(de, dn)

    def water_velocity_towards(self, aim_en_m) -> np.ndarray:
        """Through-water velocity: speed × unit vector from the DR position to the aim (0 if there)."""
        de, dn, d = self._aim_offset(aim_en_m)
        if d == 0.0:
            return np.zeros(2)
        s = self.config.speed_mps / d
        return np.array([s * de, s * dn])

    def time_to_arrive_s(self, aim_en_m) -> float:
        """Time until DR, steered straight at the aim, comes within accept_radius_m (0 if it is; inf if speed 0)."""
        _, _, d = self._aim_offset(aim_en_m)
        gap = d - self.config.accept_radius_m
        if gap <= 0.0:
            return 0.0
        return gap / self.config.speed_mps if self.config.speed_mps > 0 else math.inf

    def step(self, dt_s: float, water_velocity_en_mps) -> None:
        """Advance truth (one RK4 step), DR and the clock by dt_s at a constant water velocity."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        v = np.asarray(water_velocity_en_mps, dtype=np.float64).reshape(-1)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"water_velocity_en_mps must be two finite numbers, got {water_velocity_en_mps!r}")
        ve, vn = float(v[0]), float(v[1])
        self._true = _rk4(self._vel, self._true[0], self._true[1], ve, vn, dt_s)
        self._dr = (self._dr[0] + ve * dt_s, self._dr[1] + vn * dt_s)
        self.time_s += dt_s

    def gps_fix(self) -> np.ndarray:
        """A surface fix: truth + N(0, gps_std² I) drawn from the vehicle's rng."""
        return self.true_en_m + self.rng.normal(0.0, self.config.gps_std_m, size=2)

    def reset_dr(self, fix_en_m) -> None:
        """Restart dead reckoning from a fix (eq. 3)."""
        fix = np.asarray(fix_en_m, dtype=np.float64).reshape(-1)
        if fix.shape != (2,) or not np.all(np.isfinite(fix)):
            raise ValueError(f"fix_en_m must be two finite numbers, got {fix_en_m!r}")
        self._dr = (float(fix[0]), float(fix[1]))

    def dr_arrived(self, aim_en_m) -> bool:
        """|DR − aim| <= accept_radius_m (with 1 µm of rounding slack)."""
        return self._aim_offset(aim_en_m)[2] <= self.config.accept_radius_m + _ARRIVE_TOL_M

    def run_leg(self, aim_en_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dive now and steer at the aim until DR arrives (or max_leg_s passes).

        Steps by dt_s, the last step shortened to end exactly at the arrival. Returns
        (time_s (T,), dr_en_m (T, 2), true_en_m (T, 2)) sampled at every step, both ends
        included; the vehicle is left at the surfacing state (no fix taken).
        """
        cfg = self.config
        duration = min(self.time_to_arrive_s(aim_en_m), cfg.max_leg_s)
        if duration <= 0.0:
            raise ValueError(
                f"DR {self._dr} is already within accept_radius_m={cfg.accept_radius_m} of "
                f"aim {tuple(np.asarray(aim_en_m, dtype=float))}: the leg would be empty"
            )
        n_full = int(duration // cfg.dt_s)
        rest = duration - n_full * cfg.dt_s
        steps = [cfg.dt_s] * n_full
        if rest > 1e-9 * cfg.dt_s:
            steps.append(rest)
        elif steps:
            steps[-1] += rest
        else:
            steps.append(duration)
        ve, vn = (float(x) for x in self.water_velocity_towards(aim_en_m))

        vel, e, n = self._vel, self._true[0], self._true[1]
        truth = [(e, n)]
        for h in steps:
            e, n = _rk4(vel, e, n, ve, vn, h)
            truth.append((e, n))
        elapsed = np.concatenate(([0.0], np.cumsum(steps)))
        elapsed[-1] = duration
        dr = np.array(self._dr) + elapsed[:, None] * np.array([ve, vn])

        time_s = self.time_s + elapsed
        self._true = (e, n)
        self._dr = (float(dr[-1, 0]), float(dr[-1, 1]))
        self.time_s = float(time_s[-1])
        return time_s, dr, np.array(truth)


@dataclass(frozen=True)
class SimCycle:
    """One simulated dive: what the estimator sees plus the ground truth behind it."""

    cycle: Cycle  # DR track sampled every dt_s incl. both ends; the surfacing fix
    true_en_m: np.ndarray  # (T, 2) truth at cycle.time_s
    true_drift_en_m: np.ndarray  # ∫ w dt: true end − DR end had DR started at the true start (no GPS noise)
    target_en_m: np.ndarray  # intended target of the leg
    aim_en_m: np.ndarray  # the point actually steered to (== target unless compensated)
    miss_m: float  # |true end position − target|


def square_route(side_m: float = 25e3, center_en_m=(0.0, 0.0)) -> np.ndarray:
    """(4, 2) corners of a square, counter-clockwise from the south-west one."""
    c = np.asarray(center_en_m, dtype=np.float64).reshape(2)
    h = 0.5 * float(side_m)
    return c + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])


AimFn = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


def run_route(flow, route_en_m, start_en_m, n_cycles: int, config: VehicleConfig = VehicleConfig(),
              seed: int = 0, aim: AimFn | None = None) -> list[SimCycle]:
    """Fly n_cycles dives over the route's waypoints in order (looped), diving straight after each fix.

    The vehicle starts (truth) at start_en_m; a first noisy fix starts DR. Cycle k steers
    from its start fix toward route[k % len(route)], at `aim(k, start_fix_en_m, target_en_m)`
    if given (waypoint compensation), else at the target. Deterministic for a seed.
    """
    route = np.asarray(route_en_m, dtype=np.float64)
    if route.ndim != 2 or route.shape[1] != 2 or len(route) == 0:
        raise ValueError(f"route_en_m must have shape (K, 2) with K >= 1, got {route.shape}")
    if n_cycles < 0:
        raise ValueError(f"n_cycles must be >= 0, got {n_cycles!r}")
    vehicle = Vehicle(flow, start_en_m, config, rng=np.random.default_rng(seed))
    fix = vehicle.gps_fix()
    vehicle.reset_dr(fix)
    cycles: list[SimCycle] = []
    for k in range(n_cycles):
        target = route[k % len(route)].copy()
        aim_en_m = target.copy() if aim is None else np.asarray(
            aim(k, fix.copy(), target.copy()), dtype=np.float64).reshape(2)
        try:
            time_s, dr, truth = vehicle.run_leg(aim_en_m)
        except ValueError as exc:
            raise ValueError(f"cycle {k} (target {target}): {exc}") from None
        fix = vehicle.gps_fix()
        vehicle.reset_dr(fix)
        cycle = Cycle(time_s=time_s, dr_en_m=dr, fix_en_m=fix,
                      start_std_m=config.gps_std_m, fix_std_m=config.gps_std_m)
        cycles.append(SimCycle(
            cycle=cycle,
            true_en_m=truth,
            true_drift_en_m=(truth[-1] - truth[0]) - (dr[-1] - dr[0]),
            target_en_m=target,
            aim_en_m=aim_en_m,
            miss_m=float(np.linalg.norm(truth[-1] - target)),
        ))
    return cycles
