"""`python -m agent demo`: the bundled simulator and the agent as two processes over UDP loopback.

The simulator flies a looped square in a double gyre and writes its ground truth; the agent
detects every surfacing, learns the current and uploads compensated waypoints. The demo follows
the run from their files and prints one row per cycle as it happens. Afterwards it replays the
agent's own MCAP (the same core, deterministic) to score the estimate after every cycle against
the truth, and compares each leg with the simulator's own flight of it straight at the target,
without compensation, to show what compensation bought.

Time compression: a plan steers the next leg only if it lands while the vehicle is at the
surface, SURFACE_S of simulated time, which is SURFACE_S / speed-up of wall time, while the
agent needs wall time that grows with the machine's load. So, unless `--speedup` is given, the
demo starts at MAX_DEMO_SPEEDUP, measures how long the agent took to land its first plan, and
when that is more than 1 / LAG_MARGIN of the surface window starts again at the speed-up whose
window holds LAG_MARGIN times that lag (saying so), and so on at each new speed-up. The
simulator's telemetry keeps one cadence in simulated time (SIM_CADENCE_S), so a slower run also
sends fewer messages per wall second and loads the agent less: a lag measured while the agent
was behind on its telemetry overstates the lag at a lower speed-up, so each new try is at most
MAX_STEP_DOWN times slower than the last, and measured again.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from agent.recording.channels import SUMMARY_CYCLE_KEYS
from agent.shell.replay import replay

SQUARE_KM = 10.0
SURFACE_S = 600.0
TIME_AWARE_TOML = '[estimator]\ntime_model = "se"\nconstituents = ["M2", "S2", "K1", "O1", "inertial"]\n'
MAX_DEMO_SPEEDUP = 1000.0  # the first try; faster, the simulator's physics step coarsens
MIN_DEMO_SPEEDUP = 10.0    # the slowest the demo chooses: 8 cycles then take 2.5 h
LAG_MARGIN = 2.0           # the surface window must hold twice the first plan's lag: later plans do more work
MAX_STEP_DOWN = 4.0        # each new try at most this many times slower than the last
SIM_CADENCE_S = 10.0       # simulated s between position fixes on the link: 100 Hz of telemetry at 1000x
LEG_S = 12_000.0           # a generous simulated duration of one cycle (10 km leg at 1 m/s + surface)
MIN_TIMEOUT_S = 170.0      # the default --timeout-s: three times the nominal wall duration, at least this


def wall_hz(speedup: float) -> float:
    """The simulator's stream cap that keeps SIM_CADENCE_S at `speedup`."""
    return speedup / SIM_CADENCE_S


def speedup_for_lag(lag_s: float) -> float:
    """The speed-up whose surface window (SURFACE_S / speed-up of wall time) holds LAG_MARGIN x
    `lag_s`, rounded down to two significant digits, within [MIN_DEMO_SPEEDUP, MAX_DEMO_SPEEDUP]."""
    fastest = SURFACE_S / (LAG_MARGIN * max(lag_s, 1e-9))
    step = 10.0 ** (math.floor(math.log10(fastest)) - 1)
    return float(min(MAX_DEMO_SPEEDUP, max(MIN_DEMO_SPEEDUP, math.floor(fastest / step) * step)))


def next_speedup(lag_s: float, speedup: float) -> float:
    """The speed-up to try after the first plan landed `lag_s` after its surfacing at `speedup`:
    speedup_for_lag, but at most MAX_STEP_DOWN times slower (never faster than `speedup`)."""
    return min(speedup, max(speedup_for_lag(lag_s), MIN_DEMO_SPEEDUP, speedup / MAX_STEP_DOWN))


def default_timeout_s(cycles: int, speedup: float) -> float:
    """Wall seconds to wait for the simulator: three times the run's nominal duration, at least
    MIN_TIMEOUT_S (a busy machine slows the simulator's pacing too)."""
    return max(MIN_TIMEOUT_S, 3.0 * cycles * LEG_S / speedup)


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
    with _interrupt_deferred() as interrupted:  # a Ctrl-C inside Popen would orphan its child
        agent = subprocess.Popen([sys.executable, "-m", "agent", "run", "--connect", f"udpin:127.0.0.1:{port}",
                                  "--log-dir", str(run_dir), "--summary-json", str(paths["summary"]),
                                  "--config", str(config), *extra_agent],
                                 stdout=open(paths["agent_log"], "w"), stderr=subprocess.STDOUT, env=env)
        try:
            time.sleep(0.5)
            sim = subprocess.Popen([sys.executable, "-m", "sim", "--connect", f"udpout:127.0.0.1:{port}",
                                    "--speedup", str(speedup), "--cycles", str(cycles), "--seed", str(seed),
                                    "--truth", str(paths["truth"]), "--square-km", str(square_km),
                                    "--surface-s", str(SURFACE_S), "--autostart", "heartbeat", "--nav", nav,
                                    *extra_sim],
                                   stdout=open(paths["sim_log"], "w"), stderr=subprocess.STDOUT, env=env)
        except BaseException:
            stop_agent(agent)
            raise
    if interrupted:
        sim.kill()
        sim.wait()
        stop_agent(agent)
        raise KeyboardInterrupt
    return agent, sim, paths


@contextmanager
def _interrupt_deferred():
    """SIGINT held back (noted in the list yielded) while starting processes, in the main thread;
    the children start with the default SIGINT action (exec resets a caught signal's handler)."""
    interrupted: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield interrupted
        return
    previous = signal.signal(signal.SIGINT, lambda signum, _frame: interrupted.append(signum))
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous)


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
    """SIGTERM the agent, as a service manager stops it (after it caught up with `port`'s queue,
    when given), and wait for it: 0 when it stopped cleanly (Ctrl-C would make it 130)."""
    if port is not None and agent.poll() is None:
        wait_agent_caught_up(port)
    if agent.poll() is None:
        agent.send_signal(signal.SIGTERM)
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


def cycle_row(rec: dict, truth: dict) -> dict:
    """What a person reads of one cycle (a summary or driftnav.Cycle record) against the truth:
    the drift and its error, the forecast and its error, and the leg that ended at this
    surfacing: its arrival miss, whether it flew a compensated aim, and the simulator's own
    flight of it straight at the target (`uncompensated_miss_m`)."""
    tc, _ = nearest_truth_cycle(rec["surface_time_s"], truth)
    row = {"cycle": int(rec["index"]), "drift_m": math.hypot(rec["drift_east_m"], rec["drift_north_m"]),
           "drift_error_m": drift_error_m(rec, tc) if tc else float("nan"),
           "predicted_drift_m": math.hypot(rec["predicted_drift_east_m"], rec["predicted_drift_north_m"]),
           "forecast_error_m": math.hypot(rec["drift_east_m"] - rec["predicted_drift_east_m"],
                                          rec["drift_north_m"] - rec["predicted_drift_north_m"])}
    route = np.array(truth["route_en_m"])     # the intended mission, seq 0 = home
    seq = tc["seq"] if tc else 0
    if 0 < seq < len(route) and "arrive_true_en_m" in tc:
        target = route[seq]
        row["compensated"] = bool(np.hypot(*(np.array(tc["aim_en_m"]) - target)) > 1.0)
        row["miss_m"] = float(np.hypot(*(np.array(tc["arrive_true_en_m"]) - target)))
        if "uncompensated_arrive_true_en_m" in tc:
            row["uncompensated_miss_m"] = float(np.hypot(*(np.array(tc["uncompensated_arrive_true_en_m"]) - target)))
    return row


@contextmanager
def quiet_logs(verbose: bool):
    """The scoring replay's lines hidden unless `verbose`, its warnings too: they repeat the
    live agent's, which the demo showed as they happened."""
    logger = logging.getLogger("driftnav")
    level = logger.level
    if not verbose:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def score(mcap_path: Path, truth: dict, verbose: bool = True) -> dict:
    """Per-cycle rows (cycle_row, plus the normalized field error and the current at the
    vehicle after that cycle) from a replay of the agent's MCAP, scored against the truth."""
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

    with quiet_logs(verbose):
        rep = replay(mcap_path, on_update=on_update, progress=False)
    ups = [u for u in rep.updates if u.result is not None]
    rows = [cycle_row(rec, truth) | {"field_error": errors[k] if k < len(errors) else float("nan"),
                                     "current_east_mps": float(up.current_mean[0]),
                                     "current_north_mps": float(up.current_mean[1])}
            for k, (up, rec) in enumerate(zip(ups, rep.cycles))]
    return {"rows": rows, "hyperparameters": rep.estimator.hyperparameters_, "replay_cycles": rep.cycles}


ROW_HEADER = (f"{'cycle':>5} {'drift m':>9} {'vs truth':>9} {'forecast':>9} {'fc err':>8} {'miss m':>8} "
              f"{'uncomp m':>9}")
ROW_LEGEND = ("cycles counted from 0; per cycle: the measured drift and its error vs truth, the drift forecast "
              "before the fix and its error,\nthe arrival miss of the leg that ended there (* = flown at a "
              "compensated aim) and the same leg flown straight at its target")


def row_line(r: dict) -> str:
    miss = f"{r['miss_m']:8.0f}" if "miss_m" in r else f"{'-':>8}"
    unc = f"{r['uncompensated_miss_m']:9.0f}" if "uncompensated_miss_m" in r else f"{'-':>9}"
    mark = "*" if r.get("compensated") else " "
    return (f"{r['cycle']:>5} {r['drift_m']:9.0f} {r['drift_error_m']:9.1f} {r['predicted_drift_m']:9.0f} "
            f"{r['forecast_error_m']:8.0f} {miss}{mark}{unc}")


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
    else:
        late = [r["cycle"] for r in rows[1:] if r.get("compensated") is False]
        if late:
            reasons.append(f"the legs ending at cycle {', '.join(map(str, late))} flew uncompensated (their "
                           f"plans landed after the dive began)")
    if not live_cycles or not replay_cycles:
        reasons.append("the replay check had nothing to compare (" +
                       ("no live cycles" if not live_cycles else "the replay found no cycles") + ")")
    elif comparable(live_cycles) != comparable(replay_cycles):
        reasons.append("the replay of the MCAP does not reproduce the live cycles")
    return reasons


def comparable(cycles: list[dict]) -> list[dict]:
    """The summary's fields of each cycle but what is measured on the host (update_ms): the live
    summary holds just those, a replay's records more."""
    return [{k: c.get(k) for k in SUMMARY_CYCLE_KEYS if k != "update_ms"} for c in cycles]
