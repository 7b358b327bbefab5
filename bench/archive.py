"""Dask scaling of `reprocess`: one worker against two on an archive of simulated and real missions.

The archive: `--missions` Seaglider missions written by the simulator (`sim.gliderlogs`, NetCDF
3, `--dives` dives each, each its own seed, place and start time) plus every real mission under
`--real` (default `../shared/real-missions` beside the repository), resolved as `reprocess`
resolves them. Each run starts a LocalCluster of N single-threaded worker processes (the
`reprocess` default), imports driftnav in every worker, then times `run_missions`: every mission
one task, from submission to the last result (wall clock), and the workers' CPU time over it
(CPU / wall = the cores the run actually got). Runs alternate 1, 2, 1, 2, ... so both see the
same load; the machine is shared, so the load average is recorded per run and the best and the
spread are reported. The two runs' Datasets must agree exactly (the same replay
on any worker).

Goal (issue 23): two workers >= 1.7x the speed of one.

    python -m bench.archive --json bench/results/archive.json
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.shell.missions import find_missions
from agent.shell.reprocess import dask_client, run_missions
from bench.report import utc_stamp, write_json
from sim.gliderlogs import simulate_mission, write_seaglider_mission

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_REAL = ROOT.parent / "shared" / "real-missions"
GOAL_SPEEDUP = 1.7


def write_archive(folder: Path, missions: int, dives: int) -> None:
    """`missions` simulated Seaglider missions in `folder`, one subfolder each."""
    for i in range(missions):
        m = simulate_mission(n_dives=dives, seed=100 + i, lat0=30.0 + i, lon0=-70.0 + 0.5 * i,
                             start_unix_s=1.6e9 + i * 5 * 86400.0)
        write_seaglider_mission(folder / f"sim-{i:02d}", m)


def timed_run(missions, workers: int) -> dict:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with dask_client(workers) as client:
        client.run(__import__, "agent.shell.reprocess")            # every worker warm
        cpu0 = sum(client.run(time.process_time).values())
        started = time.perf_counter()
        results, failed = run_missions(client, missions)
        wall = time.perf_counter() - started
        cpu = sum(client.run(time.process_time).values()) - cpu0
    return {"workers": workers, "wall_s": round(wall, 2), "startup_s": round(started - t0, 2),
            "worker_cpu_s": round(cpu, 2), "cores_used": round(cpu / wall, 2),
            "load_before": round(load, 2), "load_after": round(os.getloadavg()[0], 2),
            "cycles": sum(int(r.table.accepted.sum()) for r in results), "failed": failed,
            "task_s": round(sum(r.seconds for r in results), 2), "_results": results}


def _same(a: list, b: list) -> bool:
    """The two runs' tables hold the same numbers (NaN where NaN)."""
    return len(a) == len(b) and all(
        x.table.columns.keys() == y.table.columns.keys()
        and all(np.array_equal(x.table.columns[k], y.table.columns[k], equal_nan=True) for k in x.table.columns)
        for x, y in zip(a, b))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--missions", type=int, default=24, help="simulated missions (default 24)")
    ap.add_argument("--dives", type=int, default=8, help="dives a simulated mission (default 8)")
    ap.add_argument("--real", type=Path, default=DEFAULT_REAL, help="folder of real missions (none if absent)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each worker count (default 3)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        write_archive(Path(tmp) / "sim", args.missions, args.dives)
        paths = [Path(tmp) / "sim"] + ([args.real] if args.real.is_dir() else [])
        missions, _ = find_missions(paths)
        runs = [timed_run(missions, workers) for _ in range(args.repeats) for workers in (1, 2)]
    same = all(_same(runs[0]["_results"], r["_results"]) for r in runs[1:])
    for r in runs:
        del r["_results"]
    best = {n: min(r["wall_s"] for r in runs if r["workers"] == n) for n in (1, 2)}
    walls = {n: [r["wall_s"] for r in runs if r["workers"] == n] for n in (1, 2)}
    pairs = [a["wall_s"] / b["wall_s"] for a, b in zip(runs[::2], runs[1::2])]
    speedup = best[1] / best[2]
    real = [m.name for m in missions if not m.name.startswith("sim-")]
    print(f"archive: {args.missions} simulated Seaglider missions x {args.dives} dives + {len(real)} real "
          f"({', '.join(real) or 'none'}): {len(missions)} missions, {runs[0]['cycles']} cycles")
    print(f"{'run':>3} {'workers':>7} {'wall s':>7} {'CPU s':>7} {'cores used':>10} {'startup s':>9} {'load':>11}")
    for i, r in enumerate(runs):
        print(f"{i + 1:3d} {r['workers']:7d} {r['wall_s']:7.1f} {r['worker_cpu_s']:7.1f} {r['cores_used']:10.2f} "
              f"{r['startup_s']:9.1f} {r['load_before']:5.1f}->{r['load_after']:<5.1f}")
    print(f"best: 1 worker {best[1]:.1f} s, 2 workers {best[2]:.1f} s: speed-up {speedup:.2f}x "
          f"(goal >= {GOAL_SPEEDUP}x: {'met' if speedup >= GOAL_SPEEDUP else 'NOT met'}); per pair "
          f"{min(pairs):.2f}-{max(pairs):.2f}x; the same Dataset from every run: {'yes' if same else 'NO'}")
    write_json(args.json, {"bench": "archive", "measured": utc_stamp(), "machine": platform.platform(),
                           "cpus": os.cpu_count(), "simulated_missions": args.missions, "dives": args.dives,
                           "real_missions": real, "missions": len(missions), "runs": runs,
                           "best_wall_s": best, "wall_s": walls, "pair_speedups": [round(p, 3) for p in pairs],
                           "speedup_best": round(speedup, 3), "goal_speedup": GOAL_SPEEDUP,
                           "meets_goal": speedup >= GOAL_SPEEDUP, "identical_results": same})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
