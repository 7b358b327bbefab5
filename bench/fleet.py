"""What a fleet's field is worth to each glider: fused against alone, in the simulator's oceans.

Protocol: per trial one ocean of the Monte Carlo (`bench.montecarlo.make_case`, its tidal and
drifting-eddy scenarios: the simulator's own flows) and `--gliders` gliders on one shelf, each
flying the Monte Carlo's glider protocol (0.3 m/s through water, a 4.5 km square, GPS sigma
10 m) on its own square, the squares `--spacing-km` apart around the case's route, each glider
with its own seed. Every glider's dives go through `agent.tools.fusion.fuse` -- the code behind
`driftnav fuse` -- with the configuration `fuse` uses (the default estimator, the ensemble, with
each vehicle's speed scale and heading bias learnt): each dive after a glider's first is
forecast before its fix by the fused estimate (every glider's dives that surfaced before it)
and by the same estimator fed that glider's dives alone, and scored against the dive's measured
drift. The figure: the pooled RMS of the fused forecasts over the alone ones, per trial and
over all trials (the goal: <= 0.7). Persistence (the glider's last dive's current) is beside.

    python -m bench.fleet --trials 6 --json bench/results/fleet.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from agent.core.records import Cycle
from agent.tools.fuse import fusion_config
from agent.tools.fusion import fuse
from bench.montecarlo import LATITUDE_DEG, VEHICLES, make_case
from bench.report import utc_stamp, write_json
from sim.vehicle import VehicleConfig, run_route, square_route

SCENARIOS = ("tidal", "drifting-eddy")


def fleet_offsets_m(n: int, spacing_m: float) -> np.ndarray:
    """Square centres of n gliders: on a ring of radius `spacing_m` / sqrt(2) (a square for 4)."""
    angle = 2 * np.pi * np.arange(n) / n + np.pi / 4
    return spacing_m / np.sqrt(2) * np.column_stack([np.cos(angle), np.sin(angle)])


def fleet_dives(seed: int, scenario: str, n_gliders: int, spacing_m: float, n_cycles: int) -> dict[str, list[Cycle]]:
    """{glider: its dives} of one trial: one ocean, each glider on its own square."""
    glider = VEHICLES["glider"]
    flow, route = make_case(seed, scenario, square_m=glider.square_m)
    centre = route.mean(axis=0)
    out = {}
    for k, offset in enumerate(fleet_offsets_m(n_gliders, spacing_m)):
        square = square_route(glider.square_m, centre + offset)
        sims = run_route(flow, np.roll(square, -1, axis=0), square[0], n_cycles,
                         VehicleConfig(speed_mps=glider.speed_mps, gps_std_m=10.0), seed=1000 * seed + k)
        name = f"g{k + 1}"
        out[name] = [Cycle(s.cycle.time_s, s.cycle.dr_en_m, s.cycle.fix_en_m, s.cycle.start_std_m,
                           s.cycle.fix_std_m, vehicle=name) for s in sims]
    return out


def run_trial(seed: int, scenario: str, n_gliders: int, spacing_m: float, n_cycles: int) -> dict:
    config = fusion_config(None).estimator
    config = type(config)(**{**config.__dict__, "latitude_deg": LATITUDE_DEG})
    fusion = fuse(fleet_dives(seed, scenario, n_gliders, spacing_m, n_cycles), config)
    pooled = fusion.pooled_rms_m
    return {"seed": seed, "scenario": scenario, "dives": len(fusion.cycles), "rms_m": pooled,
            "fused_over_alone": pooled["fused"] / pooled["alone"],
            "fused_over_persistence": pooled["fused"] / pooled["persistence"],
            "per_glider_fused_over_alone": {v: s.to_dict()["fused_over_alone"] for v, s in fusion.skills.items()},
            "errors_m": {k: [e for s in fusion.skills.values() for e in getattr(s, f"{k}_error_m")]
                         for k in ("fused", "alone", "persistence")}}


def _rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def summarize(trials: list[dict]) -> dict:
    out = {}
    for scenario in SCENARIOS:
        mine = [t for t in trials if t["scenario"] == scenario]
        if not mine:
            continue
        pooled = {k: _rms([e for t in mine for e in t["errors_m"][k]]) for k in ("fused", "alone", "persistence")}
        out[scenario] = {"trials": len(mine), "pooled_rms_m": pooled,
                         "fused_over_alone": pooled["fused"] / pooled["alone"],
                         "fused_over_persistence": pooled["fused"] / pooled["persistence"],
                         "median_trial_fused_over_alone": float(np.median([t["fused_over_alone"] for t in mine])),
                         "worst_trial_fused_over_alone": float(max(t["fused_over_alone"] for t in mine))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=6, help="oceans per scenario (seeds 0..N-1)")
    ap.add_argument("--gliders", type=int, default=4, help="gliders on the shelf (3-5)")
    ap.add_argument("--spacing-km", type=float, default=10.0, help="distance between neighbouring squares")
    ap.add_argument("--cycles", type=int, default=VEHICLES["glider"].n_cycles, help="dives per glider")
    ap.add_argument("--scenario", nargs="*", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    trials = []
    for scenario in args.scenario:
        for seed in range(args.trials):
            t = run_trial(seed, scenario, args.gliders, args.spacing_km * 1e3, args.cycles)
            trials.append(t)
            print(f"{scenario:>14} seed {seed}: fused {t['rms_m']['fused']:6.0f} m  alone {t['rms_m']['alone']:6.0f} m "
                  f"persistence {t['rms_m']['persistence']:6.0f} m  fused/alone {t['fused_over_alone']:.2f}",
                  file=sys.stderr, flush=True)
    summary = summarize(trials)
    print(f"{args.gliders} gliders, {args.cycles} dives each, squares {args.spacing_km:.0f} km apart: "
          f"forecast RMS of each glider's next dive (pooled over gliders and trials)")
    print(f"{'ocean':>14} {'trials':>6} {'fused m':>8} {'alone m':>8} {'persist m':>9} {'fused/alone':>11} "
          f"{'median':>7} {'worst':>6} {'fused/persist':>13}")
    for scenario, s in summary.items():
        r = s["pooled_rms_m"]
        print(f"{scenario:>14} {s['trials']:>6} {r['fused']:>8.0f} {r['alone']:>8.0f} {r['persistence']:>9.0f} "
              f"{s['fused_over_alone']:>11.2f} {s['median_trial_fused_over_alone']:>7.2f} "
              f"{s['worst_trial_fused_over_alone']:>6.2f} {s['fused_over_persistence']:>13.2f}")
    if args.json:
        write_json(args.json, {"bench": "fleet", "gliders": args.gliders, "cycles_per_glider": args.cycles,
                               "spacing_km": args.spacing_km, "estimator": "ensemble (fuse's configuration)",
                               "goal_fused_over_alone": 0.7, "summary": summary,
                               "trials": [{k: v for k, v in t.items() if k != "errors_m"} for t in trials],
                               "cpu_count": os.cpu_count(), "machine": platform.machine(),
                               "python": platform.python_version(), "date_utc": utc_stamp(),
                               "seconds": round(time.perf_counter() - t0, 1)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
