"""`python -m agent demo`: the bundled simulator and the agent as two processes over UDP loopback.

The simulator flies a looped square in a double gyre and writes its ground truth; the agent
detects every surfacing, learns the current and uploads compensated waypoints. Afterwards the
demo replays the agent's own MCAP (the same core, deterministic) to score the estimate after
every cycle against the truth, and compares each leg with the simulator's own flight of it
straight at the target, without compensation, to show what compensation bought.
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

from agent.recording.channels import SUMMARY_CYCLE_KEYS
from agent.shell.replay import replay
from agent.tools.fieldmap import plot_log

SQUARE_KM = 10.0
SURFACE_S = 600.0
TIME_AWARE_TOML = '[estimator]\ntime_model = "se"\nconstituents = ["M2", "S2", "K1", "O1", "inertial"]\n'


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_processes(run_dir: Path, *, cycles: int, seed: int, speedup: float, nav: str = "dr",
                    extra_sim: list[str] = (), extra_agent: list[str] = (), square_km: float = SQUARE_KM,
                    agent_toml: str = ""):
    """Start the agent (listening) and the simulator (sending to it); returns (agent, sim, paths)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    paths = {"truth": run_dir / "truth.json", "summary": run_dir / "summary.json", "agent_log": run_dir / "agent.log",
             "sim_log": run_dir / "sim.log", "log_dir": run_dir, "port": port}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    config = run_dir / "agent.toml"
    config.write_text(agent_toml)   # by default empty: the agent must find its speed source without a config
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


DRAIN_QUIET_S = 0.5       # the agent's socket must stay empty this long before it is stopped
DRAIN_MAX_S = 30.0        # ... but the wait for that ends after this long


def udp_socket_figures(port: int) -> tuple[int, int] | None:
    """(receive-queue bytes, datagrams dropped) of the local UDP socket bound to `port`, from
    Linux /proc/net/udp; None where unknown."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        f = line.split()
        if len(f) > 12 and int(f[1].rsplit(":", 1)[1], 16) == port:
            return int(f[4].split(":")[1], 16), int(f[-1])
    return None


def wait_agent_caught_up(port: int, quiet_s: float = DRAIN_QUIET_S, max_s: float = DRAIN_MAX_S) -> bool:
    """After the simulator stopped: wait until the agent has read everything sent to it (its
    socket's queue empty for `quiet_s`), at most `max_s`. A busy agent may be seconds behind,
    and stopping it then would lose the last surfacing. False if it never caught up (or the
    queue cannot be seen: then it waits `quiet_s` only)."""
    t0 = time.monotonic()
    empty_since = None
    while time.monotonic() - t0 < max_s:
        figures = udp_socket_figures(port)
        queued = None if figures is None else figures[0]
        if queued is None:
            time.sleep(quiet_s)
            return False
        now = time.monotonic()
        if queued:
            empty_since = None
        elif empty_since is None:
            empty_since = now
        elif now - empty_since >= quiet_s:
            return True
        time.sleep(0.05)
    return False


def stop_agent(agent: subprocess.Popen, timeout_s: float = 30.0, port: int | None = None) -> int:
    """SIGINT the agent (after it caught up with `port`'s queue, when given) and wait for it."""
    if port is not None and agent.poll() is None:
        wait_agent_caught_up(port)
    if agent.poll() is None:
        agent.send_signal(signal.SIGINT)
        try:
            return agent.wait(timeout_s)
        except subprocess.TimeoutExpired:
            agent.kill()
    return agent.wait()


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


def score(mcap_path: Path, truth: dict) -> dict:
    """Per-cycle rows scored against the simulator's truth, from a replay of the agent's MCAP.
    The uncompensated miss is the simulator's own: the same leg flown straight at the target."""
    g = truth["grid"]
    idx = np.arange(0, len(g["east_m"]), 2)  # a 15x15 scoring grid: every other truth point
    lat = np.array(g["lat_deg"])[np.ix_(idx, idx)].ravel()
    lon = np.array(g["lon_deg"])[np.ix_(idx, idx)].ravel()

    def w_true(grid: dict) -> np.ndarray:
        return np.column_stack([np.array(grid["east_mps"])[np.ix_(idx, idx)].ravel(),
                                np.array(grid["north_mps"])[np.ix_(idx, idx)].ravel()])

    errors = []

    def on_update(rep, up):
        if up.result is None:
            return
        # the estimate at its surfacing (the default time) against the truth at that fix: a flow
        # that changes in time has its grid per cycle
        tc, _ = nearest_truth_cycle(up.surfaced.cycle.surface_time_s, truth)
        truth_w = w_true((tc or {}).get("grid_at_fix", g))
        mean = rep.estimator.predict(rep.frame.to_en_m(lat, lon))[0]
        errors.append(float(np.sqrt(np.mean(np.sum((mean - truth_w) ** 2, 1)) / np.mean(np.sum(truth_w**2, 1)))))

    rep = replay(mcap_path, on_update=on_update, progress=False)
    rows = []
    ups = [u for u in rep.updates if u.result is not None]
    route = np.array(truth["route_en_m"])     # the intended mission, seq 0 = home
    for k, (up, rec) in enumerate(zip(ups, rep.cycles)):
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
            if "uncompensated_arrive_true_en_m" in tc:
                row["uncompensated_miss_m"] = float(np.hypot(*(np.array(tc["uncompensated_arrive_true_en_m"]) - target)))
        rows.append(row)
    return {"rows": rows, "hyperparameters": rep.estimator.hyperparameters_, "replay_cycles": rep.cycles}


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


def verdict_failures(truth: dict, live_cycles: list[dict], replay_cycles: list[dict], rows: list[dict],
                     sim_finished: bool) -> list[str]:
    """Why a demo run did not show what it should (empty: it did). Each reason is one line."""
    reasons = []
    if not sim_finished:
        reasons.append("the simulator did not finish its cycles")
    expected = len(truth_cycles(truth))
    if expected == 0:
        reasons.append("the simulator completed no cycle")
    elif len(live_cycles) < expected:
        reasons.append(f"the agent detected {len(live_cycles)} of {expected} surfacings")
    if expected >= 2 and not any(r.get("compensated") for r in rows):
        reasons.append("no leg flew a compensated aim")
    if not live_cycles or not replay_cycles:
        reasons.append("the replay check had nothing to compare (" +
                       ("no live cycles" if not live_cycles else "the replay found no cycles") + ")")
    elif _comparable(live_cycles) != _comparable(replay_cycles):
        reasons.append("the replay of the MCAP does not reproduce the live cycles")
    return reasons


def _comparable(cycles: list[dict]) -> list[dict]:
    """The summary's fields of each cycle but what is measured on the host (update_ms): the live
    summary holds just those, a replay's records more."""
    return [{k: c.get(k) for k in SUMMARY_CYCLE_KEYS if k != "update_ms"} for c in cycles]


def run_demo(args) -> int:
    """The demo; exit 0 only when every surfacing was seen, a compensated leg flew and the
    replay reproduced the live cycles; else 1 and one line giving the reasons."""
    t0 = time.monotonic()
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    run_dir = Path(args.log_dir) / f"demo-{stamp}"
    print(f"driftnav demo: simulator + agent over UDP loopback, {args.cycles} cycles at {args.speedup:g}x "
          f"(a {SQUARE_KM:g} km square in a double gyre, nav {args.nav}); logs in {run_dir}", flush=True)
    extra_sim = []
    if getattr(args, "flow", None):
        extra_sim += ["--flow", args.flow]
    if getattr(args, "tide_mps", None):
        extra_sim += ["--tide-mps", f"{args.tide_mps:g}"]
    # another ocean than the steady default gyre: the time-aware model (the inertial term at the
    # frame origin's latitude)
    agent_toml = TIME_AWARE_TOML if extra_sim else ""
    agent, sim, paths = start_processes(run_dir, cycles=args.cycles, seed=args.seed, speedup=args.speedup, nav=args.nav,
                                        extra_sim=extra_sim, agent_toml=agent_toml)
    sim_finished = True
    try:
        sim_finished = sim.wait(timeout=args.timeout_s) == 0
    except subprocess.TimeoutExpired:
        print(f"simulator did not finish within {args.timeout_s:.0f} s; stopping", file=sys.stderr)
        sim.kill()
        sim_finished = False
    rc = stop_agent(agent, port=paths["port"])
    if rc != 0:
        print(f"agent exited with {rc}; see {paths['agent_log']}", file=sys.stderr)
    mcaps = sorted(run_dir.glob("driftnav-*.mcap"))
    if not mcaps or not paths["truth"].exists():
        print(f"demo FAILED: no recording or truth in {run_dir}; see {paths['agent_log']} and {paths['sim_log']}",
              file=sys.stderr)
        return 1
    truth = json.loads(paths["truth"].read_text())
    result = score(mcaps[0], truth)
    rows = result["rows"]
    print("per cycle: measured drift, its error vs truth, the drift forecast before the fix and its error, "
          "normalized field error, current at the vehicle,\narrival miss of that leg (* = "
          "compensated aim) and the same leg flown at the target without compensation")
    print_rows(rows)
    live = json.loads(paths["summary"].read_text())["cycles"] if paths["summary"].exists() else []
    comp = [r for r in rows if r.get("compensated")]
    if comp:
        m_c = float(np.median([r["miss_m"] for r in comp]))
        m_u = float(np.median([r["uncompensated_miss_m"] for r in comp]))
        print(f"verdict: compensated legs missed their targets by {m_c:.0f} m (median of {len(comp)}), "
              f"uncompensated they would have missed by {m_u:.0f} m ({m_c / m_u:.2f}x)")
    else:
        print("verdict: no compensated leg flew")
    if live and result["replay_cycles"]:
        same = _comparable(live) == _comparable(result["replay_cycles"])
        print(f"replay of the MCAP reproduces the {len(live)} live cycles exactly: {'yes' if same else 'NO'}")
    else:
        print("replay of the MCAP: nothing to compare (no cycles)")
    png = args.png or run_dir / "map.png"
    try:
        plot_log(mcaps[0], png)
        print(f"map (paper Fig. 3): {png}")
    except Exception as exc:  # the plot is a bonus; the run stands without it
        print(f"map not drawn: {exc}", file=sys.stderr)
    print(f"MCAP: {mcaps[0]}   truth: {paths['truth']}   summary: {paths['summary']}")
    summary_path = args.summary_json
    if summary_path and paths["summary"].exists():
        Path(summary_path).write_text(paths["summary"].read_text())
    print(f"done in {time.monotonic() - t0:.0f} s")
    reasons = verdict_failures(truth, live, result["replay_cycles"], rows, sim_finished)
    if reasons:
        print(f"demo FAILED: {'; '.join(reasons)}", file=sys.stderr)
    return 1 if reasons else 0
