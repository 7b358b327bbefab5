"""Cost and reproducibility of one hyperparameter learning, exact gradient against numerical differences.

The case: `--cycles` simulated dives in a double gyre (40 segments, 8 stored nodes each), learned
on the estimator's window (60 most recent dives) from the configured prior, for the static
incompressible prior and the space-time one (SE coherence, M2, K1 and inertial terms at 43 N).
For each, the search with the exact gradient of the log posterior (what learning uses) and
with L-BFGS-B's forward differences (what a kernel without a derivative rule gets), each run
`1 + --nudges` times: once on the dives as simulated, then with one drift moved by k nanometres
(a change of ~1e-13 of it, rounding only). Reported: likelihood evaluations (value only, value
and gradient), learning CPU (median over the runs), the spread of the evaluation counts and of
the learned length scale across the runs (0 when the search does not depend on rounding), and
the final objective (lower is better).

    python -m bench.learning --json bench/results/learning.json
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
from agent.estimation import prior
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.gp import FunctionalGP
from bench.report import utc_stamp, write_json
from sim.flows import DoubleGyre
from sim.vehicle import VehicleConfig, run_route, square_route

MODELS = {
    "static": dict(),
    "spacetime": dict(time_model="se", constituents=("M2", "K1", "inertial"), latitude_deg=43.0),
}
NUDGED_CYCLE = 50


class Counted:
    """Counts the GP's likelihood evaluations while active (value only; value and gradient)."""

    def __enter__(self):
        self.value = self.grad = 0
        self._saved = (FunctionalGP.log_marginal_likelihood, FunctionalGP.log_marginal_likelihood_and_grad)
        value_fn, grad_fn = self._saved

        def value(gp, *a, **k):
            self.value += 1
            return value_fn(gp, *a, **k)

        def grad(gp, *a, **k):
            self.grad += 1
            return grad_fn(gp, *a, **k)

        FunctionalGP.log_marginal_likelihood, FunctionalGP.log_marginal_likelihood_and_grad = value, grad
        return self

    def __exit__(self, *exc):
        FunctionalGP.log_marginal_likelihood, FunctionalGP.log_marginal_likelihood_and_grad = self._saved


def learn_once(options: dict, cycles, nudge_m: float, exact: bool) -> dict:
    est = CurrentEstimator(learn_every=0, **options)
    for k, c in enumerate(cycles):
        if k == NUDGED_CYCLE:
            c = Cycle(c.time_s, c.dr_en_m, c.fix_en_m + nudge_m, c.start_std_m, c.fix_std_m)
        est.add_cycle(c, learn=False)
    saved = prior.has_exact_gradient
    if not exact:
        prior.has_exact_gradient = lambda kernel, noise: False
    try:
        with Counted() as n:
            t0 = time.process_time()
            hp = est.learn_hyperparameters()
            cpu_s = time.process_time() - t0
    finally:
        prior.has_exact_gradient = saved
    gp = est.gp_
    window = gp.subset(slice(max(0, gp.n_obs - est.config.learn_window), None))
    f = prior.log_posterior(window, prior.build_kernel(est.config), prior.build_noise(est.config))
    objective = f(np.concatenate([gp.kernel.theta, gp.noise.theta]), with_grad=False)[0]
    return {"value_evals": n.value, "grad_evals": n.grad, "cpu_s": cpu_s, "length_m": hp["length_m"],
            "objective": float(objective)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=100)
    ap.add_argument("--nudges", type=int, default=3, help="extra runs with one drift moved by k nanometres")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.cycles <= NUDGED_CYCLE:
        ap.error(f"--cycles must exceed {NUDGED_CYCLE} (the nudged dive)")
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    flow = DoubleGyre(0.25, 100e3, 0.4, (15e3, -10e3))
    route = square_route(25e3)
    cycles = [sc.cycle for sc in run_route(flow, np.roll(route, -1, axis=0), route[0], args.cycles,
                                           VehicleConfig(), seed=1)]
    rows = []
    for model, options in MODELS.items():
        for exact in (True, False):
            runs = [learn_once(options, cycles, k * 1e-9, exact) for k in range(args.nudges + 1)]
            evals = [r["value_evals"] + r["grad_evals"] for r in runs]
            lengths = [r["length_m"] for r in runs]
            row = {"model": model, "gradient": "exact" if exact else "differences",
                   "evals": evals[0], "grad_evals": runs[0]["grad_evals"], "evals_min": min(evals),
                   "evals_max": max(evals), "cpu_s": round(float(np.median([r["cpu_s"] for r in runs])), 3),
                   "length_m": round(lengths[0], 1), "length_spread": float(max(lengths) / min(lengths) - 1.0),
                   "objective": runs[0]["objective"]}
            rows.append(row)
            print(f"{model} {row['gradient']}: {row['evals']} evaluations, {row['cpu_s']} s", file=sys.stderr)
    print(f"one learning on the last 60 of {args.cycles} dives; {args.nudges + 1} runs each "
          f"(one drift moved by 0..{args.nudges} nm)")
    print(f"{'model':>10} {'gradient':>12} {'evals':>6} {'(grad)':>7} {'min':>5} {'max':>5} {'cpu_s':>7} "
          f"{'length_m':>10} {'spread':>9} {'objective':>14}")
    for r in rows:
        print(f"{r['model']:>10} {r['gradient']:>12} {r['evals']:>6} {r['grad_evals']:>7} {r['evals_min']:>5} "
              f"{r['evals_max']:>5} {r['cpu_s']:>7.2f} {r['length_m']:>10.1f} {r['length_spread']:>9.1e} "
              f"{r['objective']:>14.6f}")
    result = {"bench": "learning", "cycles": args.cycles, "nudges": args.nudges, "rows": rows,
              "loadavg_start": [round(x, 2) for x in load_start],
              "loadavg_end": [round(x, 2) for x in os.getloadavg()],
              "cpu_count": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
              "date_utc": utc_stamp(),
              "seconds": round(time.perf_counter() - t_start, 1)}
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
