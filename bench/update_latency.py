"""Per-surfacing update time of the estimator as cycles accumulate, up to 10^4.

Times `add_cycle` (40 segments, hyperparameters held fixed: the work done at every surfacing)
after 1..N accumulated cycles, and, apart, one hyperparameter re-learning at the same points
(the agent runs it in the background so it never delays a surfacing; up to
`--relearn-max-cycles`). The machine may be shared, so each point is the median of `--repeats`
runs of the same update on copies of the same state, and the load average is recorded with the
results. A 1000 x 1000 Cholesky factorisation is timed in the same run as the yardstick (the
goal: an update at 500 and at 5000 cycles costs at most half of it), in wall and in CPU time
(the CPU ratio is the one a busy machine does not distort). The estimator is the configured
one: the exact GP below `scalable_from` observations, the scalable form from there on
(`--scalable-from 0`: the exact GP throughout). The log-log slope of the update's CPU time
against the cycles, fitted from 100 cycles on, says how the cost grows (0: it does not), and
the process's RSS is recorded at each point. The slope is fitted from 100 cycles or twice the
switch size on (the surfacing that reaches `scalable_from` converts the estimate once, O(n)). `--time-model` / `--constituents` time the
space-time prior.

    python -m bench.update_latency --cycles 10000 --json bench/results/update_latency.json
    python -m bench.update_latency --cycles 10000 --time-model se --relearn-repeats 0 \
        --json bench/results/update_latency-se.json
    python -m bench.update_latency --cycles 10000 --time-model se --constituents M2 S2 K1 O1 inertial \
        --relearn-repeats 0 --json bench/results/update_latency-spacetime.json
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

from agent.core.estimator_config import SCALABLE_FROM
from agent.estimation.estimator import CurrentEstimator
from bench.onboard import rss_mb
from bench.yardstick import cholesky_ms
from bench.report import utc_stamp, write_json
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route


def checkpoints(n: int) -> list[int]:
    marks = [1, 2, 5, 10, 20, 50, 100, 200, 300, 400, 500, 1000, 2000, 5000, 10000]
    return [m for m in marks if m < n] + [n]


def loglog_slope(cycles, ms, first: int = 100) -> float | None:
    """Least-squares slope of log(ms) against log(cycles) over the points from `first` cycles on."""
    pts = [(math.log(c), math.log(t)) for c, t in zip(cycles, ms) if c >= first and t > 0]
    if len(pts) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def median_ms(state: CurrentEstimator, action, repeats: int) -> tuple[float, float, float, float]:
    """Wall-clock (median, min, max) and median CPU time in ms of `action(copy)` over fresh
    copies of `state` (the copying is not timed). CPU time shows the cost without the waiting
    a busy machine adds."""
    wall, cpu = [], []
    for _ in range(repeats):
        trial = state.copy()
        t0, c0 = time.perf_counter(), time.process_time()
        action(trial)
        wall.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.process_time() - c0))
    return float(np.median(wall)), float(np.min(wall)), float(np.max(wall)), float(np.median(cpu))




def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=500)
    ap.add_argument("--segments", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=7, help="update timings per point (median kept)")
    ap.add_argument("--relearn-repeats", type=int, default=3, help="0: do not time re-learning")
    ap.add_argument("--relearn-max-cycles", type=int, default=2000, help="time re-learning up to this many cycles")
    ap.add_argument("--scalable-from", type=int, default=SCALABLE_FROM,
                    help="observations from which the scalable form is used (0: the exact GP throughout)")
    ap.add_argument("--time-model", default="static", choices=("static", "se", "matern52"))
    ap.add_argument("--constituents", nargs="*", default=[])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    load_start = os.getloadavg()
    t_start = time.perf_counter()
    flow = DoubleGyre(0.25, 100e3, 0.4, (15e3, -10e3))
    route = square_route(25e3)
    est = CurrentEstimator(n_segments=args.segments, learn_every=0, time_model=args.time_model,
                           constituents=tuple(args.constituents), latitude_deg=43.0, scalable_from=args.scalable_from)
    # the dives as the agent keeps them (compact tracks): the RSS column is then the estimate's
    cycles = [est.compact_cycle(sc.cycle) for sc in
              run_route(flow, np.roll(route, -1, axis=0), route[0], args.cycles, VehicleConfig(), seed=1)]
    marks = set(checkpoints(args.cycles))
    rows = []
    for k, cycle in enumerate(cycles, start=1):
        if k in marks:
            # the k-th update, repeated on copies of the state holding k - 1 cycles
            update = median_ms(est, lambda e: e.add_cycle(cycle, learn=False), args.repeats)
        est.add_cycle(cycle, learn=False)
        if k in marks:
            relearn = median_ms(est, lambda e: e.learn_hyperparameters(), args.relearn_repeats) \
                if args.relearn_repeats and k <= args.relearn_max_cycles else (math.nan,) * 4
            rows.append({"cycles": k, "update_ms": update, "relearn_ms": relearn, "load1": os.getloadavg()[0],
                         "rss_mb": rss_mb()[0], "form": type(est.gp_).__name__})
            print(f"{k:>6} cycles  update {update[0]:8.2f} ms (cpu {update[3]:8.2f})  relearn {relearn[0]:9.1f} ms  "
                  f"rss {rows[-1]['rss_mb']:.0f} MB  {rows[-1]['form']}", file=sys.stderr, flush=True)
    chol_ms = cholesky_ms(repeats=args.repeats)
    chol_cpu_ms = cholesky_ms(repeats=args.repeats, clock=time.process_time)  # robust to a shared machine
    load_end = os.getloadavg()

    by_k = {r["cycles"]: r["update_ms"][0] for r in rows}
    cpu_k = {r["cycles"]: r["update_ms"][3] for r in rows}
    ratio = by_k[args.cycles] / by_k[10] if 10 in by_k and args.cycles != 10 else None
    fit_from = max(100, 2 * args.scalable_from)
    slope = loglog_slope(list(cpu_k), list(cpu_k.values()), fit_from)
    over = {f"update_cpu_{k}_over_cholesky_cpu_1000": round(cpu_k[k] / chol_cpu_ms, 3) for k in (500, 5000) if k in cpu_k}
    result = {
        "cycles": [r["cycles"] for r in rows],
        "update_ms": [round(r["update_ms"][0], 3) for r in rows],
        "relearn_ms": [None if math.isnan(r["relearn_ms"][0]) else round(r["relearn_ms"][0], 1) for r in rows],
        "update_ms_min": [round(r["update_ms"][1], 3) for r in rows],
        "update_ms_max": [round(r["update_ms"][2], 3) for r in rows],
        "update_cpu_ms": [round(r["update_ms"][3], 3) for r in rows],
        "load1_at_point": [round(r["load1"], 2) for r in rows],
        "rss_mb": [round(r["rss_mb"], 1) for r in rows],
        "form": [r["form"] for r in rows],
        "loglog_slope_cpu": None if slope is None else round(slope, 3), "slope_fitted_from_cycles": fit_from,
        **over,
        "scalable_from": args.scalable_from,
        f"update_ratio_{args.cycles}_over_10": None if ratio is None else round(ratio, 2),
        "cholesky_1000_ms": round(chol_ms, 3),
        f"update_{args.cycles}_over_cholesky_1000": round(by_k[args.cycles] / chol_ms, 3),
        "cholesky_1000_cpu_ms": round(chol_cpu_ms, 3),
        f"update_cpu_{args.cycles}_over_cholesky_cpu_1000": round(cpu_k[args.cycles] / chol_cpu_ms, 3),
        "time_model": args.time_model, "constituents": list(args.constituents),
        "repeats": args.repeats, "relearn_repeats": args.relearn_repeats,
        "segments": args.segments, "learn_window": est.config.learn_window, "store_nodes": est.config.store_nodes,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "loadavg_start": [round(x, 2) for x in load_start], "loadavg_end": [round(x, 2) for x in load_end],
        "cpu_count": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
        "date_utc": utc_stamp(),
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    print(f"per-surfacing update (median of {args.repeats}, hyperparameters fixed) and re-learning "
          f"(median of {args.relearn_repeats}), {args.segments} segments")
    print(f"{'cycles':>8} {'update_ms':>10} {'min':>8} {'max':>8} {'cpu_ms':>8} {'relearn_ms':>11} {'load1':>6} "
          f"{'rss_mb':>7}  form")
    for r in rows:
        (u, lo, hi, cpu), rl = r["update_ms"], r["relearn_ms"][0]
        print(f"{r['cycles']:>8} {u:>10.2f} {lo:>8.2f} {hi:>8.2f} {cpu:>8.2f} {rl:>11.1f} {r['load1']:>6.2f} "
              f"{r['rss_mb']:>7.0f}  {r['form']}")
    if slope is not None:
        print(f"log-log slope of the update's CPU time against cycles, from {fit_from} on: {slope:.2f}")
    for name, value in over.items():
        print(f"{name} = {value}")
    if ratio is not None:
        print(f"update_ms({args.cycles}) / update_ms(10) = {ratio:.2f}")
    print(f"1000x1000 Cholesky {chol_ms:.2f} ms; update_ms({args.cycles}) / Cholesky = "
          f"{by_k[args.cycles] / chol_ms:.3f}; in CPU time {cpu_k[args.cycles]:.2f} / {chol_cpu_ms:.2f} ms = "
          f"{cpu_k[args.cycles] / chol_cpu_ms:.3f}")
    print(f"load average {load_start[0]:.2f} -> {load_end[0]:.2f} on {os.cpu_count()} CPUs, {result['seconds']} s")
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
