"""Per-surfacing update time of the estimator as cycles accumulate.

Times `add_cycle` (40 segments, hyperparameters held fixed: the work done at every surfacing)
after 1..N accumulated cycles, and, apart, one hyperparameter re-learning at the same points
(the agent runs it in the background so it never delays a surfacing).

    python -m bench.update_latency --cycles 500 --json bench/results/update_latency.json
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

from agent.estimator import CurrentEstimator
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route


def checkpoints(n: int) -> list[int]:
    marks = [1, 2, 5, 10, 20, 50, 100, 200, 300, 400, 500, 1000, 2000]
    return [m for m in marks if m < n] + [n]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=500)
    ap.add_argument("--segments", type=int, default=40)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    flow = DoubleGyre(0.25, 100e3, 0.4, (15e3, -10e3))
    route = square_route(25e3)
    cycles = run_route(flow, np.roll(route, -1, axis=0), route[0], args.cycles, VehicleConfig(), seed=1)
    est = CurrentEstimator("incompressible", n_segments=args.segments, learn_every=0)
    marks = set(checkpoints(args.cycles))
    rows = []
    for k, sc in enumerate(cycles, start=1):
        t0 = time.perf_counter()
        est.add_cycle(sc.cycle, learn=False)
        update_ms = 1e3 * (time.perf_counter() - t0)
        if k in marks:
            trial = copy.deepcopy(est)
            t0 = time.perf_counter()
            trial.learn_hyperparameters()
            relearn_ms = 1e3 * (time.perf_counter() - t0)
            rows.append((k, update_ms, relearn_ms))
            print(f"{k:>6} cycles  update {update_ms:8.2f} ms  relearn {relearn_ms:9.1f} ms", file=sys.stderr)
    result = {"cycles": [r[0] for r in rows], "update_ms": [round(r[1], 3) for r in rows],
              "relearn_ms": [round(r[2], 1) for r in rows], "segments": args.segments,
              "learn_window": est.learn_window, "store_nodes": est.store_nodes}
    print(f"{'cycles':>8} {'update_ms':>10} {'relearn_ms':>11}")
    for k, u, r in rows:
        print(f"{k:>8} {u:>10.2f} {r:>11.1f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
