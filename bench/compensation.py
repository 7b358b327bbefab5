"""Navigation payoff of waypoint compensation: how close each surfacing lands to its target.

Cases exactly as bench/montecarlo.py (`make_case(seed)`: random double gyre, shifted 25 km
square, start at its first corner and visit the others in order, looped), 8 legs, GPS sigma
10 m, 1 m/s through water, 100 m accept radius. Three flights per trial, same seed (so the
same GPS noise draws), each with its own estimator updated online after every surfacing:

- none:     steer at the target;
- dac:      DacEstimator (last drift / last dive duration) + `dac_aim`;
- driftnav: CurrentEstimator() (defaults) + `compensate`.

Leg k's aim is computed from the start fix with the estimator holding cycles 0..k-1. The miss
is |true surfacing position - target|. `ratios_from_leg_4` compares the medians of all misses
pooled over legs 4..8. Legs are flown with sim.vehicle.Vehicle exactly as run_route does (same
rng, same order of draws; tests/test_compensate.py checks the two agree), because run_route
offers no hook between a surfacing and the next aim.

    python -m bench.compensation --trials 50 --seed 0 --workers 2 --json bench/results/compensation.json
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from agent.estimation.compensate import compensate, dac_aim
from agent.estimation.estimator import CurrentEstimator, DacEstimator
from bench.montecarlo import make_case
from bench.report import write_json
from sim.vehicle import VehicleConfig, run_route

N_LEGS = 8
FROM_LEG = 4
CONFIG = VehicleConfig(speed_mps=1.0, accept_radius_m=100.0, gps_std_m=10.0)
METHODS = ("none", "dac", "driftnav")


def _navigator(method: str):
    """(aim callback, on_cycle callback, predictions list) for one method, sharing one estimator."""
    cfg = CONFIG
    predictions: list = []
    if method == "none":
        return None, None, predictions
    est = DacEstimator() if method == "dac" else CurrentEstimator()

    def aim(k, fix, target):
        if method == "dac":
            ap = dac_aim(est.current_en_mps_, fix, target, cfg.speed_mps, cfg.accept_radius_m)
        else:
            ap = compensate(est, fix, target, cfg.speed_mps, cfg.accept_radius_m, start_std_m=cfg.gps_std_m)
        predictions.append(ap)
        return ap.aim_en_m

    return aim, lambda sc: est.add_cycle(sc.cycle), predictions


def run_trial(seed: int) -> dict:
    """Per-leg misses of every method on one case, plus driftnav's predicted arrival spread."""
    flow, route = make_case(seed)   # the static scenario's gyre
    targets, start = np.roll(route, -1, axis=0), route[0]
    out: dict = {}
    for method in METHODS:
        aim, on_cycle, preds = _navigator(method)
        cycles = run_route(flow, targets, start, N_LEGS, CONFIG, seed, aim, on_cycle)
        out[method] = [sc.miss_m for sc in cycles]
        if method == "driftnav":
            truth_end = np.array([sc.true_en_m[-1] for sc in cycles])
            err = truth_end - np.array([p.predicted_arrival_en_m for p in preds])
            std = np.array([p.arrival_std_m for p in preds])
            out["driftnav_z"] = (err / std).tolist()  # per-axis standardized arrival error
            out["driftnav_std"] = np.hypot(*std.T).tolist()
            out["driftnav_converged"] = [bool(p.converged) for p in preds]
            out["driftnav_iterations"] = [int(p.iterations) for p in preds]
    return out


def summarize(trials: list[dict]) -> dict:
    methods = {}
    for m in METHODS:
        miss = np.array([t[m] for t in trials])
        methods[m] = {"median": np.median(miss, axis=0).round(1).tolist(),
                      "p90": np.percentile(miss, 90, axis=0).round(1).tolist()}
    pooled = {m: float(np.median(np.array([t[m] for t in trials])[:, FROM_LEG - 1:])) for m in METHODS}
    z = np.array([t["driftnav_z"] for t in trials])  # (trials, legs, 2)
    ours = methods["driftnav"]["median"]
    std = np.array([t["driftnav_std"] for t in trials])
    return {
        "legs": list(range(1, N_LEGS + 1)),
        "methods": methods,
        "median_from_leg_4_m": {m: round(v, 1) for m, v in pooled.items()},
        "ratio_per_leg": {f"driftnav_vs_{m}": [round(d / b, 4) for d, b in zip(ours, methods[m]["median"])]
                          for m in ("none", "dac")},
        "ratios_from_leg_4": {"driftnav_vs_none": round(pooled["driftnav"] / pooled["none"], 4),
                              "driftnav_vs_dac": round(pooled["driftnav"] / pooled["dac"], 4)},
        "driftnav_uncertainty": {
            "median_predicted_std_m": np.median(std, axis=0).round(1).tolist(),
            "within_2std_per_axis": np.mean(np.abs(z) <= 2.0, axis=(0, 2)).round(3).tolist(),
        },
        "driftnav_converged_fraction": float(np.mean([t["driftnav_converged"] for t in trials])),
        "driftnav_max_iterations": int(np.max([t["driftnav_iterations"] for t in trials])),
    }


def print_table(summary: dict, file=sys.stdout) -> None:
    legs = summary["legs"]
    print("arrival miss per leg, metres (median / p90)", file=file)
    print(f"{'method':<10}" + "".join(f"{k:>14}" for k in legs), file=file)
    for name, s in summary["methods"].items():
        print(f"{name:<10}" + "".join(f"{m:>7.0f}/{p:<6.0f}" for m, p in zip(s["median"], s["p90"])), file=file)
    pooled, ratios = summary["median_from_leg_4_m"], summary["ratios_from_leg_4"]
    print(f"median miss, legs {FROM_LEG}-{legs[-1]} pooled: " + ", ".join(f"{m} {v:.0f} m" for m, v in pooled.items()),
          file=file)
    print(f"driftnav / none = {ratios['driftnav_vs_none']:.3f} (goal <= 0.3), "
          f"driftnav / dac = {ratios['driftnav_vs_dac']:.3f} (goal <= 0.6)", file=file)
    per = summary["ratio_per_leg"]
    print("per-leg median ratio driftnav/none: " + " ".join(f"{x:.3f}" for x in per["driftnav_vs_none"]), file=file)
    print("per-leg median ratio driftnav/dac:  " + " ".join(f"{x:.3f}" for x in per["driftnav_vs_dac"]), file=file)
    u = summary["driftnav_uncertainty"]
    print("driftnav predicted std (median, m): " + " ".join(f"{s:.0f}" for s in u["median_predicted_std_m"]), file=file)
    print("driftnav per-axis |error| <= 2 std: " + " ".join(f"{c:.2f}" for c in u["within_2std_per_axis"]), file=file)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="trial i uses seed + i (the same cases as bench.montecarlo)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    seeds = [args.seed + i for i in range(args.trials)]
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            trials = list(pool.map(run_trial, seeds))
    else:
        trials = [run_trial(s) for s in seeds]
    summary = summarize(trials)
    summary |= {"trials": args.trials, "seed": args.seed, "seconds": round(time.perf_counter() - t0, 1)}
    print_table(summary)
    print(f"{args.trials} trials in {summary['seconds']} s")
    write_json(args.json, summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
