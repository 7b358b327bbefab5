"""A fusion of 10^4 dives: wall and CPU time, peak memory, and the update's cost as the dives pile up.

Protocol: `--gliders` gliders (the Monte Carlo's glider protocol: 0.3 m/s, 4.5 km squares, GPS
sigma 10 m) on one shelf in one ocean (`bench.montecarlo.make_case`, seed 0), `--dives` dives
in all, fused in the order they surfaced by `agent.tools.fusion.forecasts` -- each dive forecast
before its fix, then taken in -- with each vehicle's speed scale and heading bias learnt and
the hyperparameters re-learnt every `--learn-every` dives (on the most recent `learn_window`
observations, as the agent does). The estimate takes its scalable form past `scalable_from`
observations (agent.estimation.scalable). The dives are kept as the agent keeps them (compact
tracks). Reported: the fusion's wall and CPU time, the process's peak RSS (VmHWM: simulation
included), the per-dive update time in windows of the run and its log-log slope against the
dives held, and the forecast RMS against persistence. The goal: <= 10 min and <= 2 GB.

    python -m bench.fleet_scale --dives 10000 --json bench/results/fleet_scale.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from agent.core.estimator_config import MEMBERS, EstimatorConfig
from agent.core.records import Cycle
from agent.estimation.ensemble import make_estimator
from agent.tools.fusion import by_surfacing
from bench.fleet import fleet_offsets_m
from bench.montecarlo import LATITUDE_DEG, VEHICLES, make_case
from bench.onboard import rss_mb
from bench.report import utc_stamp, write_json
from bench.update_latency import loglog_slope
from sim.vehicle import VehicleConfig, run_route, square_route


def simulate(n_gliders: int, n_dives: int, scenario: str, spacing_m: float, keep) -> dict[str, list[Cycle]]:
    """{glider: its dives, compacted by `keep`} of one ocean, `n_dives` in all."""
    glider = VEHICLES["glider"]
    flow, route = make_case(0, scenario, square_m=glider.square_m)
    centre = route.mean(axis=0)
    out = {}
    for k, offset in enumerate(fleet_offsets_m(n_gliders, spacing_m)):
        square = square_route(glider.square_m, centre + offset)
        n = n_dives // n_gliders + (k < n_dives % n_gliders)
        sims = run_route(flow, np.roll(square, -1, axis=0), square[0], n,
                         VehicleConfig(speed_mps=glider.speed_mps, gps_std_m=10.0), seed=k)
        name = f"g{k + 1}"
        out[name] = [keep(Cycle(s.cycle.time_s, s.cycle.dr_en_m, s.cycle.fix_en_m, s.cycle.start_std_m,
                                s.cycle.fix_std_m, vehicle=name)) for s in sims]
        del sims
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dives", type=int, default=10000)
    ap.add_argument("--gliders", type=int, default=10)
    ap.add_argument("--spacing-km", type=float, default=10.0)
    ap.add_argument("--scenario", default="static", choices=("static", "tidal", "drifting-eddy"))
    ap.add_argument("--prior", default="static", choices=("ensemble", *MEMBERS),
                    help="the estimator: one of the ensemble's priors, or the whole ensemble")
    ap.add_argument("--learn-every", type=int, default=500)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    config = EstimatorConfig(learn_speed_scale=True, latitude_deg=LATITUDE_DEG, learn_every=args.learn_every,
                             prior=None if args.prior == "ensemble" else MEMBERS[args.prior])
    est = make_estimator(config)
    t0 = time.perf_counter()
    dives = simulate(args.gliders, args.dives, args.scenario, args.spacing_km * 1e3, est.compact_cycle)
    cycles = by_surfacing(dives)
    sim_s = time.perf_counter() - t0
    print(f"simulated {len(cycles)} dives of {args.gliders} gliders in {sim_s:.0f} s; fusing", file=sys.stderr)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    window = max(1, len(cycles) // 20)
    rows, errors, persistence = [], [], []
    last: dict[str, Cycle] = {}
    t_win, c_win = time.perf_counter(), time.process_time()
    for k, cycle in enumerate(cycles, start=1):
        result = est.add_cycle(cycle)
        prev = last.get(cycle.vehicle)
        if prev is not None:
            errors.append(float(np.linalg.norm(result.predicted_drift_en_m - cycle.drift_en_m)))
            guess = prev.drift_en_m / prev.duration_s * cycle.duration_s
            persistence.append(float(np.linalg.norm(guess - cycle.drift_en_m)))
        last[cycle.vehicle] = cycle
        if k % window == 0 or k == len(cycles):
            n = window if k % window == 0 else k % window
            rows.append({"dives": k, "ms_per_dive": 1e3 * (time.perf_counter() - t_win) / n,
                         "cpu_ms_per_dive": 1e3 * (time.process_time() - c_win) / n, "rss_mb": rss_mb()[0],
                         "form": type(getattr(est, "gp_", None) or est.leader_.gp_).__name__})
            r = rows[-1]
            print(f"{k:>7} dives  {r['ms_per_dive']:7.1f} ms/dive (cpu {r['cpu_ms_per_dive']:7.1f})  "
                  f"rss {r['rss_mb']:6.0f} MB  {r['form']}", file=sys.stderr, flush=True)
            t_win, c_win = time.perf_counter(), time.process_time()
    wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    peak_mb = rss_mb()[1]
    fit_from = 2 * config.scalable_from
    slope = loglog_slope([r["dives"] for r in rows], [r["cpu_ms_per_dive"] for r in rows], fit_from)
    rms = math.sqrt(np.mean(np.square(errors)))
    rms_p = math.sqrt(np.mean(np.square(persistence)))
    print(f"{len(cycles)} dives of {args.gliders} gliders ({args.scenario} ocean, {args.prior} estimator, "
          f"re-learnt every {args.learn_every}):")
    print(f"{'dives':>7} {'ms/dive':>8} {'cpu ms':>8} {'rss MB':>7}  form")
    for r in rows:
        print(f"{r['dives']:>7} {r['ms_per_dive']:>8.1f} {r['cpu_ms_per_dive']:>8.1f} {r['rss_mb']:>7.0f}  {r['form']}")
    print(f"fusion {wall_s:.0f} s wall, {cpu_s:.0f} s CPU (goal 600 s); peak RSS {peak_mb:.0f} MB (goal 2048); "
          f"log-log slope of the CPU per dive from {fit_from} dives: "
          f"{'n/a' if slope is None else f'{slope:.2f}'}; forecast RMS {rms:.0f} m, persistence {rms_p:.0f} m")
    write_json(args.json, {
        "bench": "fleet_scale", "dives": len(cycles), "gliders": args.gliders, "scenario": args.scenario,
        "estimator": args.prior, "learn_every": args.learn_every, "scalable_from": config.scalable_from,
        "fusion_wall_s": round(wall_s, 1), "fusion_cpu_s": round(cpu_s, 1), "simulation_s": round(sim_s, 1),
        "peak_rss_mb": round(peak_mb, 1), "goal_s": 600, "goal_rss_mb": 2048,
        "loglog_slope_cpu": None if slope is None else round(slope, 3), "slope_fitted_from_dives": fit_from,
        "forecast_rms_m": round(rms, 1), "persistence_rms_m": round(rms_p, 1),
        "windows": [{k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()} for r in rows],
        "load1_end": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(), "machine": platform.machine(),
        "python": platform.python_version(), "date_utc": utc_stamp()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
