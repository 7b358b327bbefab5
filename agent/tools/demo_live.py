"""The demo's run as it happens: the two processes followed from their files (the simulator's
truth JSON, the agent's summary JSON and log), one row per cycle printed as the agent reports it,
the time compression chosen from how far the agent lags (see agent.tools.demo), then the score."""

from __future__ import annotations

import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.tools.demo import (LAG_MARGIN, MAX_DEMO_SPEEDUP, ROW_HEADER, ROW_LEGEND, SQUARE_KM, SURFACE_S,
                              TIME_AWARE_TOML, comparable, cycle_row, default_timeout_s, next_speedup,
                              row_line, score, start_processes, stop_agent, truth_cycles, verdict_failures, wall_hz)
from agent.tools.fieldmap import plot_log

FIRST_PLAN_WAIT_S = 30.0   # how long the demo waits for the first plan before judging the agent too slow
POLL_S = 0.05
# The agent's log lines when a compensated plan has landed or was given up (agent/navigation/scheduler.py).
PLAN_LANDED = "waypoints uploaded"
PLAN_GIVEN_UP = re.compile(r"compensated plan of t=.* (abandoned|superseded)")
# A warning or an error in the agent's log (agent.__main__'s format: time, level, logger, message).
LOG_PROBLEM = re.compile(r"^\S+ (WARNING|ERROR|CRITICAL) +(\S+): (.*)$")


def _read_json(path: Path, seen: dict) -> dict | None:
    """`path` parsed if it changed since the last call (None otherwise, or while it is absent).
    Both writers replace the file whole (a new inode each time), so two writes within one tick
    of the file system's clock still differ."""
    try:
        st = path.stat()
    except OSError:
        return None
    stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
    if seen.get(path) == stamp:
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):        # replaced whole, but a reader may still lose a race
        return None
    seen[path] = stamp
    return doc


@dataclass
class RunWatch:
    """A running demo followed from its files: the simulator's truth JSON, the agent's summary
    JSON and its log; wall times (monotonic s) of each surfacing's fix and each landed plan."""

    paths: dict
    truth: dict | None = None
    cycles: list = field(default_factory=list)         # the agent's summary cycles
    fix_wall_s: dict = field(default_factory=dict)     # truth cycle index -> when its fix was first seen
    plans_wall_s: list = field(default_factory=list)   # when each landed (or given-up) plan was logged
    problems: list = field(default_factory=list)       # the agent's warnings and errors not yet shown
    _mtimes: dict = field(default_factory=dict)
    _log_at: int = 0

    def poll(self, now_s: float) -> list[dict]:
        """Read what changed; the agent's new cycles (summary records)."""
        truth = _read_json(self.paths["truth"], self._mtimes)
        if truth is not None:
            self.truth = truth
            for tc in truth_cycles(truth):
                self.fix_wall_s.setdefault(tc["index"], now_s)
        try:
            with open(self.paths["agent_log"], "rb") as f:
                f.seek(self._log_at)
                text = f.read()
        except OSError:
            text = b""
        whole = text[:text.rfind(b"\n") + 1]
        self._log_at += len(whole)
        for line in whole.decode("utf-8", "replace").splitlines():
            if PLAN_LANDED in line or PLAN_GIVEN_UP.search(line):
                self.plans_wall_s.append(now_s)
            if (m := LOG_PROBLEM.match(line)) is not None:
                self.problems.append(f"{m.group(1).lower()}: {m.group(3)}")
        summary = _read_json(self.paths["summary"], self._mtimes)
        new = []
        if summary is not None and len(summary["cycles"]) > len(self.cycles):
            new = summary["cycles"][len(self.cycles):]
            self.cycles = summary["cycles"]
        return new

    def plan_lag_s(self, index: int, now_s: float) -> float | None:
        """Wall s from truth cycle `index`'s fix to the first plan logged after it; while none
        has been, the time waited so far if that is already FIRST_PLAN_WAIT_S, else None."""
        fix = self.fix_wall_s.get(index)
        if fix is None:
            return None
        landed = [t for t in self.plans_wall_s if t >= fix]
        if landed:
            return landed[0] - fix
        return now_s - fix if now_s - fix >= FIRST_PLAN_WAIT_S else None


@dataclass
class Attempt:
    """One run of the two processes at one speed-up."""

    speedup: float
    run_dir: Path
    paths: dict
    sim_finished: bool = False
    agent_rc: int | None = None
    rows: list = field(default_factory=list)
    first_lag_s: float | None = None
    slower: float | None = None       # set when the agent lagged too far: the speed-up to try next
    lags_s: list = field(default_factory=list)
    rows_shown: int = 0


def fly(run_dir: Path, speedup: float, args, *, adaptive: bool, extra_sim: list, agent_toml: str,
        out=sys.stdout) -> Attempt:
    """The simulator and the agent at `speedup` until the simulator finishes (or the timeout);
    a row per cycle printed as the agent reports it. `adaptive`: stop early, with
    `Attempt.slower` set, when the first plan lands too late for this speed-up."""
    agent, sim, paths = start_processes(run_dir, cycles=args.cycles, seed=args.seed, speedup=speedup, nav=args.nav,
                                        extra_sim=[*extra_sim, "--max-wall-hz", f"{wall_hz(speedup):g}"],
                                        agent_toml=agent_toml)
    at = Attempt(speedup, run_dir, paths)
    watch = RunWatch(paths)
    timeout_s = args.timeout_s or default_timeout_s(args.cycles, speedup)
    held: list[dict] = []                  # rows waiting for the verdict on the first plan

    def show(rows: list[dict]) -> None:
        for line in watch.problems:             # the agent's own warnings, as they happen
            print(f"  agent {line}", file=out, flush=True)
        watch.problems.clear()
        if rows and not at.rows_shown:
            print(ROW_HEADER, file=out, flush=True)
        for row in rows:
            print(row_line(row), file=out, flush=True)
        at.rows_shown += len(rows)

    t0 = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            finished = sim.poll() is not None
            for rec in watch.poll(now):
                row = cycle_row(rec, watch.truth or {"cycles": [], "route_en_m": []})
                at.rows.append(row)
                held.append(row)
            if at.first_lag_s is None and watch.truth is not None:
                at.first_lag_s = watch.plan_lag_s(0, now)
                if at.first_lag_s is not None:
                    target = next_speedup(at.first_lag_s, speedup)
                    if adaptive and target < speedup:
                        at.slower = target
                        show([])                # what the agent warned of meanwhile (falling behind ...)
                        return at
            if at.first_lag_s is not None or finished or not adaptive:
                show(held)
                held = []
            if finished:
                at.sim_finished = sim.returncode == 0
                break
            if now - t0 > timeout_s:
                print(f"the simulator did not finish within {timeout_s:.0f} s; stopping", file=sys.stderr)
                break
            time.sleep(POLL_S)
        at.agent_rc = stop_agent(agent, port=paths["port"])
        late = [cycle_row(rec, watch.truth or {"cycles": [], "route_en_m": []})
                for rec in watch.poll(time.monotonic())]   # what the agent reported while it caught up
        at.rows += late
        show(held + late)
        at.lags_s = [lag for k in sorted(watch.fix_wall_s)
                     if (lag := watch.plan_lag_s(k, math.inf)) is not None and math.isfinite(lag)]
        return at
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
        if agent.poll() is None:
            at.agent_rc = stop_agent(agent)


def run_demo(args) -> int:
    """The demo; exit 0 only when every surfacing was seen, every leg from the second flew a
    compensated aim and the replay reproduced the live cycles; else 1 and one line giving the
    reasons."""
    t0 = time.monotonic()
    verbose = getattr(args, "verbose", False)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    base = Path(args.log_dir) / f"demo-{stamp}"
    extra_sim = []
    if getattr(args, "flow", None):
        extra_sim += ["--flow", args.flow]
    if getattr(args, "tide_mps", None):
        extra_sim += ["--tide-mps", f"{args.tide_mps:g}"]
    # another ocean than the steady default gyre: the time-aware model (the inertial term at the
    # frame origin's latitude)
    agent_toml = TIME_AWARE_TOML if extra_sim else ""
    adaptive = args.speedup is None
    speedup = MAX_DEMO_SPEEDUP if adaptive else args.speedup
    print(f"driftnav demo: simulator + agent over UDP loopback, {args.cycles} cycles (a {SQUARE_KM:g} km square "
          f"in {args.flow or 'a double gyre'}, nav {args.nav}); logs in {base}\n{ROW_LEGEND}", flush=True)
    while True:
        window = SURFACE_S / speedup
        how = "the fastest tried first" if adaptive and speedup == MAX_DEMO_SPEEDUP else \
            "chosen from the agent's lag" if adaptive else "as given"
        print(f"time compression {speedup:g}x ({how}): the vehicle stays {window:.2f} s at the surface, "
              f"telemetry at {wall_hz(speedup):g} Hz", flush=True)
        at = fly(base / f"x{speedup:g}", speedup, args, adaptive=adaptive, extra_sim=extra_sim,
                 agent_toml=agent_toml)
        if at.slower is None:
            break
        print(f"the agent landed its first plan {at.first_lag_s:.2f} s after the surfacing; the {window:.2f} s "
              f"the vehicle stays up at {speedup:g}x are less than {LAG_MARGIN:g} times that: starting again at "
              f"{at.slower:g}x and measuring again", flush=True)
        speedup = at.slower
    return _report(at, args, verbose, t0)


def _report(at: Attempt, args, verbose: bool, t0: float) -> int:
    """Score the final attempt, print the verdict and where the files are; the exit code."""
    paths, run_dir = at.paths, at.run_dir
    if at.agent_rc not in (0, None):
        print(f"agent exited with {at.agent_rc}; see {paths['agent_log']}", file=sys.stderr)
    if at.lags_s:
        print(f"plans landed {np.median(at.lags_s):.2f} s after the surfacing (median of {len(at.lags_s)}, "
              f"max {max(at.lags_s):.2f} s); the vehicle stays {SURFACE_S / at.speedup:.2f} s at the surface at "
              f"{at.speedup:g}x")
    mcaps = sorted(run_dir.glob("driftnav-*.mcap"))
    if not mcaps or not paths["truth"].exists():
        print(f"demo FAILED: no recording or truth in {run_dir}; see {paths['agent_log']} and {paths['sim_log']}",
              file=sys.stderr)
        return 1
    truth = json.loads(paths["truth"].read_text())
    result = score(mcaps[0], truth, verbose=verbose)
    rows = result["rows"]
    if rows:
        print("field error after each cycle (RMS error / RMS current over the area): "
              + " ".join(f"{r['field_error']:.3f}" for r in rows))
        last = rows[-1]
        print(f"current at the vehicle after cycle {last['cycle']}: E {last['current_east_mps']:+.3f} N "
              f"{last['current_north_mps']:+.3f} m/s")
    live = json.loads(paths["summary"].read_text())["cycles"] if paths["summary"].exists() else []
    comp = [r for r in rows if r.get("compensated")]
    if comp:
        m_c = float(np.median([r["miss_m"] for r in comp]))
        m_u = float(np.median([r["uncompensated_miss_m"] for r in comp]))
        print(f"verdict: {len(comp)} of {len([r for r in rows if 'compensated' in r])} legs flew compensated; they "
              f"missed their targets by {m_c:.0f} m (median), uncompensated they would have missed by {m_u:.0f} m "
              f"({m_c / m_u:.3f}x)")
    else:
        print("verdict: no compensated leg flew")
    if live and result["replay_cycles"]:
        same = comparable(live) == comparable(result["replay_cycles"])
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
    if args.summary_json and paths["summary"].exists():
        Path(args.summary_json).write_text(paths["summary"].read_text())
    print(f"done in {time.monotonic() - t0:.0f} s")
    reasons = verdict_failures(truth, live, result["replay_cycles"], rows, at.sim_finished)
    if reasons:
        print(f"demo FAILED: {'; '.join(reasons)}", file=sys.stderr)
    return 1 if reasons else 0
