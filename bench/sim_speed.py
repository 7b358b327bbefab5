"""CPU cost of the simulator per simulated day, by navigation mode, flow and options.

Steps the pure autopilot (no sockets) through 8 cycles of the default 25 km square at 2000x,
the setting of the end-to-end tests, and reports process CPU seconds per simulated day and
messages produced. The machine may be shared: CPU time, not wall time, is measured.

    python -m bench.sim_speed --json bench/results/sim_speed.json
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

from bench.report import write_json
from sim.autopilot import Autopilot, SimConfig

CASES = {
    "dr": {},
    "ardusub": {"nav": "ardusub"},
    "ardusub+dvl": {"nav": "ardusub", "dvl": True},
    "px4": {"autopilot": "px4"},
    "unsteady-gyre+tide": {"flow": "unsteady-double-gyre", "tide_mps": 0.2,
                           "tide_constituents": ("M2", "S2", "K1")},
}
DAY_S = 86400.0


def measure(options: dict, cycles: int, speedup: float) -> dict:
    ap = Autopilot(SimConfig(speedup=speedup, cycles=cycles, **options))
    t0 = time.process_time()
    n = 0
    while not ap.finished:
        n += len(ap.step(ap.runner.dt_s))
    cpu = time.process_time() - t0
    return {"cpu_s": round(cpu, 3), "sim_s": round(ap.time_s, 1), "messages": n,
            "cpu_s_per_sim_day": round(cpu / (ap.time_s / DAY_S), 3),
            "cpu_share_at_speedup": round(cpu / (ap.time_s / speedup), 4)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sim_speed", description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=8)
    p.add_argument("--speedup", type=float, default=2000.0)
    p.add_argument("--json", type=Path, help="write the results here")
    args = p.parse_args(argv)
    rows = {name: measure(opts, args.cycles, args.speedup) for name, opts in CASES.items()}
    print(f"{'case':22s} {'sim h':>7s} {'msgs':>8s} {'CPU s':>7s} {'CPU s/day':>10s} {'core at speedup':>16s}")
    for name, r in rows.items():
        print(f"{name:22s} {r['sim_s'] / 3600:7.1f} {r['messages']:8d} {r['cpu_s']:7.2f} "
              f"{r['cpu_s_per_sim_day']:10.2f} {100 * r['cpu_share_at_speedup']:15.1f}%")
    write_json(args.json, {"bench": "sim_speed", "cycles": args.cycles, "speedup": args.speedup,
                           "date": datetime.date.today().isoformat(), "loadavg": list(os.getloadavg()),
                           "cases": rows}, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
