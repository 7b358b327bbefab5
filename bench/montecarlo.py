"""The paper's Monte Carlo (Fig. 5), in static and time-varying oceans.

Protocol: random double gyres (L = 100 km by default, peak 0.1-0.4 m/s, random rotation,
offset and sign), a 25 km square route shifted by U[-10, 10] km visited in order and looped,
1 m/s through water, 100 m surfacing tolerance, GPS sigma 10 m, 8 cycles, fixed seeds.

Per cycle k and method:
- field error at the surfacing time t_k: RMS |w_est(t_k) - w_true(t_k)| on a 15x15 grid over the
  route's bounding box + 5 km, divided by the RMS true speed there;
- forecast error: |predicted - true drift| (m) of dive k+1, forecast after k surfacings along
  dive k+1's dead-reckoned track (a ninth dive is flown for cycle 8).

Scenarios (`--scenario`): static (the paper's), oscillating (Shadden's time-dependent double
gyre, eps = 0.25, period 2 days), tidal (the gyre plus a uniform M2 tidal ellipse of 0.05-0.2 m/s
and a K1 one of half that), inertial (the gyre plus a 0.05-0.15 m/s inertial oscillation at
43 N), drifting-eddy (a Gaussian eddy of 15-30 km radius drifting at 2-10 cm/s). Methods:
incompressible (static), spacetime (incompressible x SE in time + tidal and inertial terms),
spacetime-steady (the same plus a steady incompressible part beside the evolving one),
standard, dac (last drift / duration, everywhere) and persistence (the forecast a pilot makes: the
last dive's DAC times the next duration; its field is the last DAC everywhere, as dac's).
`fixed-<km>` methods hold the length scale at that value (the hindsight comparison for
`--gyre-km`).

`--vehicle glider` flies the same oceans the way a glider does: 0.3 m/s through water on a 4.5 km
square (dives of ~4 h, the real missions' 3-5 h), 14 cycles. Every case is the simulator's own:
its flows (`sim.flows`, `sim.unsteady`) flown by its vehicle (`sim.vehicle.run_route`).

    python -m bench.montecarlo --scenario tidal --trials 100 --workers 1 --json bench/results/montecarlo-tidal.json
    python -m bench.montecarlo --vehicle glider --scenario oscillating --json bench/results/montecarlo-glider-oscillating.json
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.estimation.ensemble import Ensemble
from agent.estimation.estimator import CurrentEstimator, DacEstimator
from bench.report import utc_stamp, write_json
from sim.flows import random_double_gyre
from sim.unsteady import (
    TIDAL_RELATIVE_AMPLITUDE, DriftingEddy, InertialOscillation, TidalEllipse, UnsteadyDoubleGyre, WithTide,
)
from sim.vehicle import VehicleConfig, run_route, square_route

GRID_N = 15
MARGIN_M = 5e3
LATITUDE_DEG = 43.0
SCENARIOS = ("static", "oscillating", "tidal", "inertial", "drifting-eddy")
SPACETIME = dict(time_model="se", constituents=("M2", "S2", "K1", "O1", "inertial"), latitude_deg=LATITUDE_DEG)
DEFAULT_METHODS = ("ensemble", "incompressible", "spacetime", "standard", "dac", "persistence")
# The forecast's 95 % circle: 2.45 per-axis standard deviations (chi-square, 2 degrees of freedom).
CIRCLE_95 = math.sqrt(-2.0 * math.log(0.05))


@dataclass(frozen=True)
class Vehicle:
    """How the trials fly: route size, through-water speed, cycles scored."""

    square_m: float
    speed_mps: float
    n_cycles: int


VEHICLES = {"auv": Vehicle(25e3, 1.0, 8),        # the paper's protocol
            "glider": Vehicle(4.5e3, 0.3, 14)}   # ~4 h dives, a few days' mission


def make_estimator(name: str):
    """A fresh estimator for a method name (None for the forecast-only persistence)."""
    if name == "ensemble":   # the agent's default: every candidate prior, combined by its forecasts
        return Ensemble(latitude_deg=LATITUDE_DEG)
    if name == "incompressible":
        return CurrentEstimator()
    if name == "spacetime":
        return CurrentEstimator(**SPACETIME)
    if name == "spacetime-steady":   # a permanent part beside the evolving one
        return CurrentEstimator(**SPACETIME, steady_var_mps2=0.5)
    if name == "standard":
        return CurrentEstimator(kernel="standard")
    if name == "paper":
        return CurrentEstimator(mode="paper", learn_every=0)
    if name in ("dac", "persistence"):
        return DacEstimator()
    if name == "batch":
        return CurrentEstimator()
    if name.startswith("fixed-"):
        return CurrentEstimator(length_m=float(name[6:]) * 1e3, fixed=("length_m",))
    raise ValueError(f"unknown method {name!r}")


def make_case(seed: int, scenario: str = "static", gyre_m: float = 100e3, square_m: float = 25e3):
    """One case: a truth flow (velocity(points, time_s)) and a shifted square route."""
    rng = np.random.default_rng(seed)
    gyre = random_double_gyre(rng, gyre_m)
    route = square_route(square_m, rng.uniform(-10e3, 10e3, size=2))
    extra = np.random.default_rng([seed, 1])  # the time-varying parts: the static draw stays the same
    if scenario == "static":
        flow = gyre
    elif scenario == "oscillating":
        flow = UnsteadyDoubleGyre(gyre.peak_speed_mps, gyre.length_m, offset_en_m=gyre.offset_en_m,
                                  rotation_rad=gyre.rotation_rad, phase_rad=float(extra.uniform(0, 2 * math.pi)))
    elif scenario == "tidal":
        major = float(extra.uniform(0.05, 0.2))
        m2 = TidalEllipse(major, ("M2",), float(extra.uniform(0, 0.5)), float(extra.uniform(0, 180)),
                          float(extra.uniform(0, 360)))
        k1 = TidalEllipse(0.5 * major / TIDAL_RELATIVE_AMPLITUDE["K1"], ("K1",), 0.5 * float(extra.uniform(0, 1)),
                          float(extra.uniform(0, 180)), float(extra.uniform(0, 360)))
        flow = WithTide(WithTide(gyre, m2), k1)
    elif scenario == "inertial":
        flow = WithTide(gyre, InertialOscillation(float(extra.uniform(0.05, 0.15)), LATITUDE_DEG,
                                                  float(extra.uniform(0, 360))))
    elif scenario == "drifting-eddy":
        centre = route.mean(axis=0) + extra.uniform(-20e3, 20e3, size=2)
        heading = extra.uniform(0, 2 * math.pi)
        speed = float(extra.uniform(0.02, 0.1))
        flow = DriftingEddy(tuple(centre), float(extra.uniform(15e3, 30e3)),
                            float(extra.uniform(0.1, 0.4)) * (1 if extra.random() < 0.5 else -1),
                            (speed * math.cos(heading), speed * math.sin(heading)))
    else:
        raise ValueError(f"unknown scenario {scenario!r}: expected one of {SCENARIOS}")
    return flow, route


def error_grid(route: np.ndarray) -> np.ndarray:
    lo, hi = route.min(axis=0) - MARGIN_M, route.max(axis=0) + MARGIN_M
    e, n = np.meshgrid(np.linspace(lo[0], hi[0], GRID_N), np.linspace(lo[1], hi[1], GRID_N))
    return np.column_stack([e.ravel(), n.ravel()])


def normalized_error(w_est: np.ndarray, w_true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((w_est - w_true) ** 2, axis=1)) / np.mean(np.sum(w_true**2, axis=1))))


def simulate(seed: int, scenario: str, gyre_m: float, vehicle: Vehicle = VEHICLES["auv"]):
    """(flow, route, dives): n_cycles + 1 dives, each (cycle, true drift)."""
    flow, route = make_case(seed, scenario, gyre_m, vehicle.square_m)
    sims = run_route(flow, np.roll(route, -1, axis=0), route[0], vehicle.n_cycles + 1,
                     VehicleConfig(speed_mps=vehicle.speed_mps, gps_std_m=10.0), seed=seed)
    return flow, route, [(s.cycle, s.true_drift_en_m) for s in sims]


def run_trial(seed: int, methods=None, scenario: str = "static", gyre_m: float = 100e3, vehicle: str = "auv") -> dict:
    """{method: {"field": [per cycle], "forecast_m": [per cycle]}} on one case."""
    flow, route, dives = simulate(seed, scenario, gyre_m, VEHICLES[vehicle])
    grid = error_grid(route)
    out = {}
    for name in methods or DEFAULT_METHODS:
        est = make_estimator(name)
        field, forecast, covered = [], [], []
        for k in range(len(dives) - 1):
            cycle = dives[k][0]
            est.add_cycle(cycle)
            if name == "batch":
                est.refine()
            t = cycle.surface_time_s
            field.append(normalized_error(est.predict(grid, t)[0], flow.velocity(grid, t)))
            nxt, true_drift = dives[k + 1]
            mean, cov = est.predict_drift(nxt.time_s, nxt.dr_en_m)
            forecast.append(float(np.hypot(*(mean - true_drift))))
            covered.append(bool(forecast[-1] <= CIRCLE_95 * math.sqrt(0.5 * np.trace(cov))))
        out[name] = {"field": field, "forecast_m": forecast, "covered": covered}
    return out


def mission_rms_m(forecast_m: np.ndarray) -> np.ndarray:
    """Per trial, the RMS forecast error over every dive forecast from at least two surfacings
    (as `agent replay` scores a mission: all dives but the first)."""
    return np.sqrt(np.mean(np.square(forecast_m[:, 1:]), axis=1))


def summarize(trials: list[dict], scenario: str) -> dict:
    methods = {}
    for name in trials[0]:
        row = {}
        if trials[0][name]["field"]:
            errs = np.array([t[name]["field"] for t in trials])
            row |= {"median": np.median(errs, axis=0).round(4).tolist(),
                    "p90": np.percentile(errs, 90, axis=0).round(4).tolist()}
        fc = np.array([t[name]["forecast_m"] for t in trials])
        row |= {"forecast_median_m": np.median(fc, axis=0).round(1).tolist(),
                "forecast_p90_m": np.percentile(fc, 90, axis=0).round(1).tolist(),
                "forecast_rms_median_m": round(float(np.median(mission_rms_m(fc))), 1),
                "coverage_95": round(float(np.mean([t[name]["covered"][1:] for t in trials])), 3)}
        methods[name] = row
    if "persistence" in methods:   # the replay skill report's measure, trial by trial
        base = mission_rms_m(np.array([t["persistence"]["forecast_m"] for t in trials]))
        for name, row in methods.items():
            rms = mission_rms_m(np.array([t[name]["forecast_m"] for t in trials]))
            row["forecast_rms_vs_persistence_median"] = round(float(np.median(rms / base)), 3)
    n_cycles = len(next(iter(trials[0].values()))["forecast_m"])
    return {"scenario": scenario, "cycles": list(range(1, n_cycles + 1)), "methods": methods}


def print_table(summary: dict, file=sys.stdout) -> None:
    cycles = summary["cycles"]
    print(f"scenario {summary['scenario']}: normalized current error at the surfacing time (median / p90)", file=file)
    print(f"{'method':<15}" + "".join(f"{c:>13}" for c in cycles), file=file)
    for name, s in summary["methods"].items():
        if "median" in s:
            cells = "".join(f"{m:>6.3f}/{p:<6.3f}" for m, p in zip(s["median"], s["p90"]))
            print(f"{name:<15}{cells}", file=file)
    print("next-dive drift forecast error, m (median / p90)", file=file)
    for name, s in summary["methods"].items():
        cells = "".join(f"{m:>6.0f}/{p:<6.0f}" for m, p in zip(s["forecast_median_m"], s["forecast_p90_m"]))
        print(f"{name:<15}{cells}", file=file)
    print("mission forecast RMS (dives 2.., median over trials; and its ratio to persistence's)", file=file)
    for name, s in summary["methods"].items():
        ratio = s.get("forecast_rms_vs_persistence_median")
        print(f"{name:<15}{s['forecast_rms_median_m']:>8.0f} m" + (f"  {ratio:.2f}x" if ratio is not None else "")
              + f"  95 % circle holds {100 * s['coverage_95']:.0f} %", file=file)


def plot(summary: dict, trials, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    cycles = np.array(summary["cycles"])
    for name in summary["methods"]:
        if not trials[0][name]["field"]:
            continue
        errs = np.array([t[name]["field"] for t in trials])
        lo, med, hi = np.percentile(errs, [10, 50, 90], axis=0)
        ax.plot(cycles, med, marker="o", label=name)
        ax.fill_between(cycles, lo, hi, alpha=0.15)
    ax.set_xlabel("surfacing (cycle)")
    ax.set_ylabel("normalized error")
    ax.set_ylim(0, 1)
    ax.set_title(f"Monte Carlo ({summary['scenario']}), {len(trials)} trials (median, 10-90 % band)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="trial i uses seed + i")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--scenario", choices=SCENARIOS, default="static")
    ap.add_argument("--gyre-km", type=float, default=100.0, help="gyre size L")
    ap.add_argument("--vehicle", choices=tuple(VEHICLES), default="auv",
                    help="auv: the paper's 25 km square at 1 m/s, 8 cycles; glider: 4.5 km at 0.3 m/s, 14 cycles")
    ap.add_argument("--methods", nargs="*", help="default: " + " ".join(DEFAULT_METHODS) +
                    "; also paper, batch, fixed-<km>")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--png", type=Path)
    args = ap.parse_args(argv)
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    seeds = [args.seed + i for i in range(args.trials)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        n = len(seeds)
        trials = list(pool.map(run_trial, seeds, [args.methods] * n, [args.scenario] * n, [args.gyre_km * 1e3] * n,
                               [args.vehicle] * n))
    summary = summarize(trials, args.scenario)
    load_end = os.getloadavg()
    summary |= {"trials": args.trials, "seed": args.seed, "gyre_km": args.gyre_km, "vehicle": args.vehicle,
                "workers": args.workers,
                "seconds": round(time.perf_counter() - t0, 1),
                "loadavg_start": [round(x, 2) for x in load_start], "loadavg_end": [round(x, 2) for x in load_end],
                "cpu_count": os.cpu_count(),
                "date_utc": utc_stamp()}
    print_table(summary)
    print(f"{args.trials} trials in {summary['seconds']} s on {args.workers} workers, "
          f"load average {load_start[0]:.2f} -> {load_end[0]:.2f} on {os.cpu_count()} CPUs")
    write_json(args.json, summary)
    if args.png:
        plot(summary, trials, args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
