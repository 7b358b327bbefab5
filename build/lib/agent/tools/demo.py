"""`python -m agent demo`: the bundled simulator and the agent as two processes over UDP loopback.

The simulator flies a looped square in a double gyre and writes its ground truth; the agent
detects every surfacing, learns the current and uploads compensated waypoints. Afterwards the
demo replays the agent's own MCAP (the same core, deterministic) to score the estimate after
every cycle against the truth, and flies each leg again in the true current without
compensation (the simulator's physics) to show what compensation bought.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agent.shell.replay import replay

SQUARE_KM = 10.0
SURFACE_S = 600.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_processes(run_dir: Path, *, cycles: int, seed: int, speedup: float, nav: str = "dr",
                    extra_sim: list[str] = (), extra_agent: list[str] = (), square_km: float = SQUARE_KM):
    """Start the agent (listening) and the simulator (sending to it); returns (agent, sim, paths)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    paths = {"truth": run_dir / "truth.json", "summary": run_dir / "summary.json", "agent_log": run_dir / "agent.log",
             "sim_log": run_dir / "sim.log", "log_dir": run_dir}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # The simulated vehicle reports its through-water speed in VFR_HUD.airspeed, as a speed log
    # does; the agent's own dead reckoning (needed with --nav ardusub) uses it.
    config = run_dir / "agent.toml"
    config.write_text('[detector]\nspeed_source = "vfr_hud"\n')
    agent = subprocess.Popen([sys.executable, "-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}",
                              "--log-dir", str(run_dir), "--summary-json", str(paths["summary"]), "--config", str(config),
                              *extra_agent],
                             stdout=open(paths["agent_log"], "w"), stderr=subprocess.STDOUT, env=env)
    time.sleep(0.5)
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}",
                            "--speedup", str(speedup), "--cycles", str(cycles), "--seed", str(seed),
                            "--truth", str(paths["truth"]), "--square-km", str(square_km),
                            "--surface-s", str(SURFACE_S), "--autostart", "heartbeat", "--nav", nav, *extra_sim],
                           stdout=open(paths["sim_log"], "w"), stderr=subprocess.STDOUT, env=env)
    return agent, sim, paths


def stop_agent(agent: subprocess.Popen, timeout_s: float = 30.0) -> int:
    if agent.poll() is None:
        agent.send_signal(signal.SIGINT)
        try:
            return agent.wait(timeout_s)
        except subprocess.TimeoutExpired:
            agent.kill()
    return agent.wait()


def flow_from_truth(truth: dict):
    from sim.flows import DoubleGyre, GaussianEddy, UniformFlow

    kinds = {"DoubleGyre": DoubleGyre, "UniformFlow": UniformFlow, "GaussianEddy": GaussianEddy}
    params = {k: (tuple(v) if isinstance(v, list) else v) for k, v in truth["flow"]["params"].items()}
    return kinds[truth["flow"]["type"]](**params)


def truth_cycles(truth: dict) -> list[dict]:
    """The simulator's finished cycles (dive to first fix) from its --truth JSON."""
    return [c for c in truth["cycles"] if c.get("closed") and c.get("first_fix_time_s") is not None]


def fix_boot_s(tc: dict, truth: dict) -> float:
    """A truth cycle's first-fix time on the autopilot's boot clock (the agent's), across reboots."""
    f = tc["first_fix_time_s"]
    return f - max([0.0] + [r for r in truth.get("reboots_s", []) if r <= f])


def nearest_truth_cycle(surface_time_s: float, truth: dict) -> tuple[dict | None, float]:
    """The truth cycle whose first fix is nearest an agent cycle's surfacing fix, and how far off (s)."""
    cycles = truth_cycles(truth)
    if not cycles:
        return None, math.inf
    tc = min(cycles, key=lambda c: abs(fix_boot_s(c, truth) - surface_time_s))
    return tc, abs(fix_boot_s(tc, truth) - surface_time_s)


def drift_error_m(cycle: dict, tc: dict) -> float:
    """|agent drift - true drift| of one summary/driftnav.Cycle record against its truth cycle."""
    return math.hypot(cycle["drift_east_m"] - tc["true_drift_en_m"][0], cycle["drift_north_m"] - tc["true_drift_en_m"][1])


def score(mcap_path: Path, truth: dict, speed_mps: float = 1.0, accept_radius_m: float = 100.0) -> dict:
    """Per-cycle rows scored against the simulator's truth, from a replay of the agent's MCAP."""
    from sim.vehicle import Vehicle, VehicleConfig

    g = truth["grid"]
    idx = np.arange(0, len(g["east_m"]), 2)  # method.md's 15x15 grid: every other truth point
    lat = np.array(g["lat_deg"])[np.ix_(idx, idx)].ravel()
    lon = np.array(g["lon_deg"])[np.ix_(idx, idx)].ravel()
    w_true = np.column_stack([np.array(g["east_mps"])[np.ix_(idx, idx)].ravel(),
                              np.array(g["north_mps"])[np.ix_(idx, idx)].ravel()])
    errors = []

    def on_update(agent, up):
        if up.result is None:
            return
        pts = agent.detector.frame.to_en_m(lat, lon)
        mean = agent.worker.estimator.predict(pts)[0]
        errors.append(float(np.sqrt(np.mean(np.sum((mean - w_true) ** 2, 1)) / np.mean(np.sum(w_true**2, 1)))))

    agent = replay(mcap_path, on_update=on_update, progress=False)
    flow = flow_from_truth(truth)
    rows = []
    ups = [u for u in agent.updates if u.result is not None]
    route = np.array(truth["route_en_m"])     # the intended mission, seq 0 = home
    for k, (up, rec) in enumerate(zip(ups, agent.cycles)):
        tc, _ = nearest_truth_cycle(rec["surface_time_s"], truth)
        row = {"cycle": k + 1, "drift_m": math.hypot(rec["drift_east_m"], rec["drift_north_m"]),
               "drift_error_m": drift_error_m(rec, tc),
               "predicted_drift_m": math.hypot(rec["predicted_drift_east_m"], rec["predicted_drift_north_m"]),
               "forecast_error_m": math.hypot(rec["drift_east_m"] - rec["predicted_drift_east_m"],
                                              rec["drift_north_m"] - rec["predicted_drift_north_m"]),
               "field_error": errors[k] if k < len(errors) else float("nan"),
               "current_east_mps": float(up.current_mean[0]), "current_north_mps": float(up.current_mean[1])}
        seq = tc["seq"]
        if 0 < seq < len(route):
            target = route[seq]
            aim = np.array(tc["aim_en_m"])
            row["compensated"] = bool(np.hypot(*(aim - target)) > 1.0)
            row["miss_m"] = float(np.hypot(*(np.array(tc["arrive_true_en_m"]) - target)))
            veh = Vehicle(flow, np.array(tc["start_true_en_m"]), VehicleConfig(speed_mps=speed_mps,
                                                                               accept_radius_m=accept_radius_m))
            veh.reset_dr(np.array(tc["start_dr_en_m"]))
            veh.run_leg(target)
            row["uncompensated_miss_m"] = float(np.hypot(*(veh.true_en_m - target)))
        rows.append(row)
    return {"rows": rows, "hyperparameters": agent.worker.estimator.hyperparameters_, "replay_cycles": agent.cycles}


def print_rows(rows, file=sys.stdout) -> None:
    print(f"{'cycle':>5} {'drift m':>9} {'vs truth':>9} {'forecast':>9} {'fc err':>8} {'field err':>9} "
          f"{'current E,N m/s':>17} {'miss m':>8} {'uncomp m':>9}", file=file)
    for r in rows:
        miss = f"{r['miss_m']:8.0f}" if "miss_m" in r else f"{'-':>8}"
        unc = f"{r['uncompensated_miss_m']:9.0f}" if "uncompensated_miss_m" in r else f"{'-':>9}"
        mark = "*" if r.get("compensated") else " "
        print(f"{r['cycle']:>5} {r['drift_m']:9.0f} {r['drift_error_m']:9.1f} {r['predicted_drift_m']:9.0f} "
              f"{r['forecast_error_m']:8.0f} {r['field_error']:9.3f} {r['current_east_mps']:+8.3f},"
              f"{r['current_north_mps']:+.3f} {miss}{mark}{unc}", file=file)


def run_demo(args) -> int:
    t0 = time.monotonic()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    run_dir = Path(args.log_dir) / f"demo-{stamp}"
    print(f"driftnav demo: simulator + agent over UDP loopback, {args.cycles} cycles at {args.speedup:g}x "
          f"(a {SQUARE_KM:g} km square in a double gyre, nav {args.nav}); logs in {run_dir}", flush=True)
    agent, sim, paths = start_processes(run_dir, cycles=args.cycles, seed=args.seed, speedup=args.speedup, nav=args.nav)
    try:
        sim.wait(timeout=args.timeout_s)
    except subprocess.TimeoutExpired:
        print(f"simulator did not finish within {args.timeout_s:.0f} s; stopping", file=sys.stderr)
        sim.kill()
    rc = stop_agent(agent)
    if rc != 0:
        print(f"agent exited with {rc}; see {paths['agent_log']}", file=sys.stderr)
    mcaps = sorted(run_dir.glob("driftnav-*.mcap"))
    if not mcaps or not paths["truth"].exists():
        print(f"no recording or truth in {run_dir}; see {paths['agent_log']} and {paths['sim_log']}", file=sys.stderr)
        return 1
    truth = json.loads(paths["truth"].read_text())
    result = score(mcaps[0], truth)
    rows = result["rows"]
    print("per cycle: measured drift, its error vs truth, the drift forecast before the fix and its error, "
          "normalized field error (method.md), current at the vehicle,\narrival miss of that leg (* = "
          "compensated aim) and the same leg flown at the target without compensation")
    print_rows(rows)
    live = json.loads(paths["summary"].read_text())["cycles"] if paths["summary"].exists() else []
    same = [{k: v for k, v in c.items() if k != "update_ms"} for c in live] == \
           [{k: v for k, v in c.items() if k != "update_ms"} for c in result["replay_cycles"]]
    comp = [r for r in rows if r.get("compensated")]
    if comp:
        m_c = float(np.median([r["miss_m"] for r in comp]))
        m_u = float(np.median([r["uncompensated_miss_m"] for r in comp]))
        print(f"verdict: compensated legs missed their targets by {m_c:.0f} m (median of {len(comp)}), "
              f"uncompensated they would have missed by {m_u:.0f} m ({m_c / m_u:.2f}x)")
    else:
        print("verdict: no compensated leg yet (too few cycles)")
    print(f"replay of the MCAP reproduces the live cycles exactly: {'yes' if same else 'NO'}")
    png = args.png or run_dir / "map.png"
    try:
        from agent.tools.fieldmap import plot_log

        plot_log(mcaps[0], png)
        print(f"map (paper Fig. 3): {png}")
    except Exception as exc:  # the plot is a bonus; the run stands without it
        print(f"map not drawn: {exc}", file=sys.stderr)
    print(f"MCAP: {mcaps[0]}   truth: {paths['truth']}   summary: {paths['summary']}")
    summary_path = args.summary_json
    if summary_path:
        Path(summary_path).write_text(paths["summary"].read_text())
    print(f"done in {time.monotonic() - t0:.0f} s")
    return 0 if rows and same else 1
