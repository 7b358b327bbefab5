"""The demo's two processes (simulator + agent over UDP loopback) for end-to-end tests, with
a speed-up that adapts to what this machine lets the agent keep up with.

Speed-up and margin: the simulated vehicle stays 600 s at the surface, i.e. 600/speedup wall
seconds, and a compensated leg needs the surfacing confirmed, the estimate updated and the
plan verified and uploaded inside that window. bench/load.py measures that latency at
0.1-0.5 s (median) on this kind of machine, mostly mission-protocol round trips, so 2000x
(a 0.3 s window) has no margin to spare, 1000x about 1.5x and 500x 2.5x or more. The agent's
work per wall second is set by the simulator's stream cap (`--max-wall-hz`, 200 Hz by default
for position, GPS and attitude), not by the speed-up; so each slower attempt also lowers the
cap in proportion (`WALL_HZ_PER_SPEEDUP`): the streams keep the same cadence in simulated
time as at 2000x (a fix every 10 s) while the agent gets half the messages per wall second.

A run first tries 2000x and, if the agent did not keep up (a surfacing missed, or fewer than
half the legs flown compensated), runs again at 1000x, then 500x. Tests check behaviour on
the run that kept up; if none did, or the simulator did not finish, they fail saying so.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agent.tools.demo import start_processes, stop_agent, truth_cycles

SPEEDUPS = (2000.0, 1000.0, 500.0)
SIM_WALL_MARGIN = 3.0      # wall timeout: this many times the run's nominal wall duration ...
SIM_MIN_TIMEOUT_S = 150.0  # ... and never less
LEG_S = 12_000.0           # a generous simulated duration of one cycle (10 km leg at 1 m/s + surface)
WALL_HZ_PER_SPEEDUP = 0.1  # the simulator's stream cap: its default 200 Hz at 2000x


def run_demo_processes(run_dir: Path, *, cycles: int, nav: str = "dr", speedup: float = 2000.0, seed: int = 0,
                       extra_sim=(), extra_agent=(), timeout_s: float | None = None,
                       max_wall_hz: float | None = None) -> dict:
    """Run the simulator to completion against a live agent; returns the run's files, parsed.
    `sim_rc` is None when the simulator did not finish within `timeout_s` (default: from the
    cycles and speed-up, with SIM_WALL_MARGIN). `max_wall_hz`: the simulator's stream cap
    (default: its own)."""
    if max_wall_hz is not None:
        extra_sim = [*extra_sim, "--max-wall-hz", f"{max_wall_hz:g}"]
    if timeout_s is None:
        timeout_s = max(SIM_MIN_TIMEOUT_S, SIM_WALL_MARGIN * cycles * LEG_S / speedup)
    agent, sim, paths = start_processes(run_dir, cycles=cycles, seed=seed, speedup=speedup, nav=nav,
                                        extra_sim=list(extra_sim), extra_agent=list(extra_agent))
    try:
        sim_rc = sim.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim.wait()
        sim_rc = None
    agent_rc = stop_agent(agent, port=paths["port"])
    mcaps = sorted(run_dir.glob("driftnav-*.mcap"))
    out = dict(paths, sim_rc=sim_rc, agent_rc=agent_rc, mcaps=mcaps, mcap=mcaps[0] if mcaps else None,
               speedup=speedup, timeout_s=timeout_s, cycles_wanted=cycles)
    out["truth_data"] = json.loads(paths["truth"].read_text()) if paths["truth"].exists() else None
    out["summary_data"] = json.loads(paths["summary"].read_text()) if paths["summary"].exists() else None
    out["agent_log_text"] = paths["agent_log"].read_text()
    return out


def _tail(path: Path, n: int = 1500) -> str:
    return path.read_text()[-n:] if path.exists() else "(no file)"


def unfinished_reason(run: dict) -> str | None:
    """Why the simulator's side of a run cannot be judged (None: it finished with cycles)."""
    if run["sim_rc"] is None:
        return (f"the simulator did not finish {run['cycles_wanted']} cycles at {run['speedup']:g}x within "
                f"{run['timeout_s']:.0f} s; its log ends: {_tail(run['sim_log'])}")
    if run["sim_rc"] != 0:
        return f"the simulator exited with {run['sim_rc']}; its log ends: {_tail(run['sim_log'])}"
    truth = run["truth_data"]
    if not truth or not truth.get("finished") or not truth_cycles(truth):
        return f"the simulator finished without completed cycles; its log ends: {_tail(run['sim_log'])}"
    return None


def compensated_legs(truth: dict) -> tuple[int, int]:
    """(legs flown toward a moved aim, legs with a target) from the simulator's truth."""
    route = np.array(truth["route_en_m"])
    legs = [tc for tc in truth_cycles(truth) if 0 < tc["seq"] < len(route)]
    moved = sum(bool(np.hypot(*(np.array(tc["aim_en_m"]) - route[tc["seq"]])) > 1.0) for tc in legs)
    return moved, len(legs)


def kept_up_reason(run: dict, need_compensation: bool = True) -> str | None:
    """Why the agent did not keep up in a finished run (None: it did): a surfacing missed, or
    (`need_compensation`) fewer than half the legs compensated (uploads that landed after the
    next dive began)."""
    summary = run["summary_data"]
    n_truth = len(truth_cycles(run["truth_data"]))
    n_agent = len(summary["cycles"]) if summary else 0
    if n_agent < n_truth:
        return f"the agent detected {n_agent} of {n_truth} surfacings at {run['speedup']:g}x"
    moved, legs = compensated_legs(run["truth_data"])
    if need_compensation and moved < legs // 2:
        return f"only {moved} of {legs} legs flew a compensated aim at {run['speedup']:g}x"
    return None


def adaptive_demo(run_dir: Path, *, cycles: int, nav: str = "dr", speedups=SPEEDUPS, need_compensation: bool = True,
                  stream_hz: float = WALL_HZ_PER_SPEEDUP, **kwargs) -> dict:
    """run_demo_processes at the first speed-up the agent keeps up with (see the module
    docstring); `tries` lists the reasons of the runs before it. pytest.fail if the simulator
    did not finish, or the agent kept up at none. `stream_hz`: the position, GPS and attitude
    streams' rate in simulated time (the rest at half of it); the wall rate is that x speed-up."""
    tries = []
    for speedup in speedups:
        run = run_demo_processes(run_dir / f"x{speedup:g}", cycles=cycles, nav=nav, speedup=speedup,
                                 max_wall_hz=stream_hz * speedup, **kwargs)
        reason = unfinished_reason(run)
        if reason is not None:
            pytest.fail(reason, pytrace=False)
        reason = kept_up_reason(run, need_compensation)
        if reason is None:
            run["tries"] = tries
            return run
        tries.append(reason)
    pytest.fail("the agent kept up at no speed-up: " + "; ".join(tries) + f"; agent log ends: "
                f"{run['agent_log_text'][-1500:]}", pytrace=False)

