"""The paper's Monte Carlo (Fig. 5): normalized current error after each surfacing.

Protocol (method.md): random double gyres (L = 100 km, peak 0.1-0.4 m/s, random rotation,
offset and sign), a 25 km square route shifted by U[-10, 10] km visited in order and looped,
1 m/s through water, 100 m surfacing tolerance, GPS sigma 10 m, 8 cycles, fixed seeds. Error
= RMS |w_est - w_true| on a 15x15 grid over the route's bounding box + 5 km, divided by the
RMS true speed there.

    python -m bench.montecarlo --trials 100 --seed 0 --workers 2 --json bench/results/montecarlo.json
"""

from __future__ import annotations

import os

import agent  # noqa: E402,F401  -- first: one BLAS thread (see agent/__init__.py), before numpy loads

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from agent.estimation.estimator import CurrentEstimator, DacEstimator  # noqa: E402
from sim.flows import random_double_gyre  # noqa: E402
from sim.vehicle import VehicleConfig, run_route, square_route  # noqa: E402

N_CYCLES = 8
GRID_N = 15
MARGIN_M = 5e3


def method_factories():
    """Each compared method as a zero-argument constructor of a fresh estimator."""
    return {
        "incompressible": lambda: CurrentEstimator("incompressible"),
        "standard": lambda: CurrentEstimator("standard"),
        "paper": lambda: CurrentEstimator("incompressible", mode="paper", learn_every=0),
        "dac": DacEstimator,
        "batch": lambda: CurrentEstimator("incompressible"),
    }


def make_case(seed: int):
    """One Monte Carlo case: a random double gyre and a shifted 25 km square route."""
    rng = np.random.default_rng(seed)
    flow = random_double_gyre(rng)
    route = square_route(25e3, rng.uniform(-10e3, 10e3, size=2))
    return flow, route


def error_grid(route: np.ndarray) -> np.ndarray:
    lo, hi = route.min(axis=0) - MARGIN_M, route.max(axis=0) + MARGIN_M
    e, n = np.meshgrid(np.linspace(lo[0], hi[0], GRID_N), np.linspace(lo[1], hi[1], GRID_N))
    return np.column_stack([e.ravel(), n.ravel()])


def normalized_error(w_est: np.ndarray, w_true: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((w_est - w_true) ** 2, axis=1)) / np.mean(np.sum(w_true**2, axis=1))))


def run_trial(seed: int, methods: list[str] | None = None) -> dict[str, list[float]]:
    """Errors after each cycle for every method on one case."""
    flow, route = make_case(seed)
    # start at the first corner and visit the others in order, looping
    cycles = run_route(flow, np.roll(route, -1, axis=0), route[0], N_CYCLES, VehicleConfig(gps_std_m=10.0), seed=seed)
    grid = error_grid(route)
    w_true = flow.velocity(grid)
    out = {}
    for name, factory in method_factories().items():
        if methods and name not in methods:
            continue
        est = factory()
        errors = []
        for sc in cycles:
            est.add_cycle(sc.cycle)
            if name == "batch":
                est.refine()
            errors.append(normalized_error(est.predict(grid)[0], w_true))
        out[name] = errors
    return out


def summarize(trials: list[dict[str, list[float]]]) -> dict:
    methods = {}
    for name in trials[0]:
        errs = np.array([t[name] for t in trials])
        methods[name] = {"median": np.median(errs, axis=0).round(4).tolist(),
                         "p90": np.percentile(errs, 90, axis=0).round(4).tolist()}
    return {"cycles": list(range(1, N_CYCLES + 1)), "methods": methods}


def print_table(summary: dict, file=sys.stdout) -> None:
    cycles = summary["cycles"]
    print("normalized current error (median / p90) after each surfacing", file=file)
    print(f"{'method':<15}" + "".join(f"{c:>13}" for c in cycles), file=file)
    for name, s in summary["methods"].items():
        cells = "".join(f"{m:>6.3f}/{p:<6.3f}" for m, p in zip(s["median"], s["p90"]))
        print(f"{name:<15}{cells}", file=file)


def plot(summary: dict, trials, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    cycles = np.array(summary["cycles"])
    for name in summary["methods"]:
        errs = np.array([t[name] for t in trials])
        lo, med, hi = np.percentile(errs, [10, 50, 90], axis=0)
        ax.plot(cycles, med, marker="o", label=name)
        ax.fill_between(cycles, lo, hi, alpha=0.15)
    ax.set_xlabel("surfacing (cycle)")
    ax.set_ylabel("normalized error")
    ax.set_ylim(0, 1)
    ax.set_title(f"Monte Carlo, {len(trials)} double gyres (median, 10-90 % band)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="trial i uses seed + i")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--methods", nargs="*", help="subset of: " + " ".join(method_factories()))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--png", type=Path)
    args = ap.parse_args(argv)
    load_start = os.getloadavg()
    t0 = time.perf_counter()
    seeds = [args.seed + i for i in range(args.trials)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        trials = list(pool.map(run_trial, seeds, [args.methods] * len(seeds)))
    summary = summarize(trials)
    load_end = os.getloadavg()
    summary |= {"trials": args.trials, "seed": args.seed, "workers": args.workers,
                "seconds": round(time.perf_counter() - t0, 1),
                "loadavg_start": [round(x, 2) for x in load_start], "loadavg_end": [round(x, 2) for x in load_end],
                "cpu_count": os.cpu_count(),
                "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
    print_table(summary)
    print(f"{args.trials} trials in {summary['seconds']} s on {args.workers} workers, "
          f"load average {load_start[0]:.2f} -> {load_end[0]:.2f} on {os.cpu_count()} CPUs")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1))
    if args.png:
        plot(summary, trials, args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
