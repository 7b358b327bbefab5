"""Faults injected vs cycles still detected: the simulator against the live agent, once per fault.

    python -m bench.faults --json bench/results/faults.json

Each run: `python -m sim` (double gyre, 10 km square, 2000x) feeding `python -m agent run` over
UDP loopback, as the demo does, with one fault switched on. The table compares the agent's
cycles with the simulator's truth: truth cycles, cycles detected (matched by the boot time of
the surfacing fix), the median and max |measured drift - true drift|, and the compensated uploads
(attempts that landed / failed; plans abandoned after all retries). Every run uses the same
agent configuration: the simulator's through-water speed given (`speed_mps`), detector
timeouts for a thinned, lossy link (telemetry every 10 s of simulated time at 2000x: 2 minutes
before a stream counts as stopped, 3 before a DR hole drops a cycle), and a 2 s link watchdog.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from agent.tools.demo import drift_error_m, nearest_truth_cycle, start_processes, stop_agent, truth_cycles
from bench.report import write_json

AGENT_TOML = """link_quiet_s = 2.0
[detector]
frozen_timeout_s = 240.0
max_gap_s = 300.0
speed_mps = 1.0
"""

FAULTS = [
    ("none", "-", []),
    ("packet loss", "30 % both ways", ["--loss", "0.3"]),
    ("duplicates", "20 %", ["--duplicate", "0.2"]),
    ("reordering", "10 %, by 1-3 packets", ["--reorder", "0.1"]),
    ("corrupted bytes", "10 % of packets", ["--corrupt", "0.1"]),
    ("bad first fix", "50 %, 30-300 m, HDOP 3-10", ["--bad-fix-prob", "0.5"]),
    ("GPS glitches", "30 % of later fixes, 50-500 m", ["--gps-glitch", "0.3"]),
    ("late EKF origin", "no LOCAL_POSITION_NED for 15 min", ["--origin-delay-s", "900"]),
    ("autopilot reboot", "at 5000 s (mid-dive)", ["--reboot-at", "5000"]),
    ("link silent", "6000 s from 22000 s", ["--silence-at", "22000", "--silence-s", "6000"]),
    ("mission NACK", "40 % of uploads", ["--mission-nack", "0.4"]),
    ("wrong sequence", "30 % of requests/answers", ["--mission-wrong-seq", "0.3"]),
    ("mission silent", "never answers", ["--mission-ignore", "1.0"]),
]


def score(doc: dict, summary: dict, tol_s: float = 200.0) -> dict:
    truth = truth_cycles(doc)
    errors, used = [], set()
    for c in summary.get("cycles", []):
        if not truth:
            break
        t, off_s = nearest_truth_cycle(c["surface_time_s"], doc)
        if off_s > tol_s or t["index"] in used:
            continue
        used.add(t["index"])
        errors.append(drift_error_m(c, t))
    ups = summary.get("uploads", [])
    return {"truth_cycles": len(truth), "detected": len(errors),
            "median_drift_error_m": float(np.median(errors)) if errors else None,
            "max_drift_error_m": float(np.max(errors)) if errors else None,
            "uploads_ok": sum(1 for u in ups if u.get("ok")), "upload_attempts_failed": sum(1 for u in ups if not u.get("ok")),
            "plans_abandoned": sum(1 for u in ups if u.get("gave_up"))}


def run_one(name: str, setting: str, args: list[str], root: Path, cycles: int, speedup: float, seed: int) -> dict:
    run_dir = root / name.replace(" ", "-")
    run_dir.mkdir(parents=True, exist_ok=True)
    toml = run_dir / "faults.toml"
    toml.write_text(AGENT_TOML)
    t0 = time.monotonic()
    agent, sim, paths = start_processes(run_dir, cycles=cycles, seed=seed, speedup=speedup,
                                        extra_sim=args, extra_agent=["--config", str(toml)])
    try:
        sim_rc = sim.wait(timeout=240)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim_rc = None
    agent_rc = stop_agent(agent)
    row = {"fault": name, "setting": setting, "sim_args": args, "sim_rc": sim_rc, "agent_rc": agent_rc,
           "wall_s": round(time.monotonic() - t0, 1)}
    try:
        doc = json.loads(paths["truth"].read_text())
        summary = json.loads(paths["summary"].read_text()) if paths["summary"].exists() else {}
        row |= score(doc, summary)
    except (OSError, ValueError) as exc:
        row["error"] = str(exc)
    log = paths["agent_log"].read_text(errors="replace")
    row["agent_errors"] = sum(1 for ln in log.splitlines() if " ERROR " in ln)
    row["agent_traceback"] = "Traceback" in log
    return row


def print_table(rows, file=sys.stdout) -> None:
    head = (f"{'fault':<17} {'setting':<33} {'truth':>5} {'found':>5} {'drift err m':>11} {'max':>6} "
            f"{'uploads ok/failed':>17} {'abandoned':>9}")
    print(head, file=file)
    print("-" * len(head), file=file)
    for r in rows:
        med = r.get("median_drift_error_m")
        med = f"{med:11.1f}" if med is not None else f"{'-':>11}"
        worst = r.get("max_drift_error_m")
        med += f" {worst:6.0f}" if worst is not None else f" {'-':>6}"
        ups = f"{r.get('uploads_ok', 0)}/{r.get('upload_attempts_failed', 0)}"
        print(f"{r['fault']:<17} {r['setting']:<33} {r.get('truth_cycles', 0):>5} {r.get('detected', 0):>5} {med} "
              f"{ups:>17} {r.get('plans_abandoned', 0):>9}", file=file)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.faults", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the rows here")
    ap.add_argument("--cycles", type=int, default=4)
    ap.add_argument("--speedup", type=float, default=2000.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parallel", type=int, default=2, help="runs at a time (each is two processes)")
    ap.add_argument("--only", nargs="*", help="fault names to run (default all)")
    ap.add_argument("--log-dir", type=Path, default=Path("logs/bench-faults"))
    args = ap.parse_args(argv)
    faults = [f for f in FAULTS if not args.only or f[0] in args.only]
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    root = args.log_dir / stamp
    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=max(1, args.parallel)) as pool:
        rows = list(pool.map(lambda f: run_one(*f, root, args.cycles, args.speedup, args.seed), faults))
    print(f"faults injected vs cycles still detected: simulator vs live agent, {args.cycles} cycles at "
          f"{args.speedup:g}x, seed {args.seed} ({time.monotonic() - t0:.0f} s; logs in {root})")
    print_table(rows)
    write_json(args.json, {"cycles": args.cycles, "speedup": args.speedup, "seed": args.seed,
                           "agent_config": AGENT_TOML, "rows": rows})
    bad = [r["fault"] for r in rows if r.get("sim_rc") != 0 or r.get("agent_rc") != 0 or r.get("agent_traceback")]
    if bad:
        print(f"runs with a failed process or a traceback: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
