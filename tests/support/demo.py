"""The demo's two processes (simulator + agent over UDP loopback) for end-to-end tests.

A run goes at the one speed-up its test names, and what an end-to-end test checks must not
depend on the agent keeping up with it. The agent's socket holds what it has not read yet
(4 MB) and a run ends only once the agent has read everything (`agent.tools.demo.stop_agent`),
so a busy machine delays the agent's view of every surfacing but loses none; a compensated plan,
though, changes its leg only if it lands while the vehicle is still at the surface (600 s of
simulated time: 0.6 s of wall time at 1000x), and bench/load.py measures the time to land it at
0.1-0.8 s idle and 2.6 s beside four busy processes. So end-to-end tests check that uploads land
or say why not, never how many legs flew compensated; what compensation buys is checked in one
process, where no clock runs (tests/test_demo_truth.py).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from agent.tools.demo import default_timeout_s, start_processes, stop_agent, truth_cycles


def run_demo_processes(run_dir: Path, *, cycles: int, nav: str = "dr", speedup: float = 2000.0, seed: int = 0,
                       extra_sim=(), extra_agent=(), timeout_s: float | None = None,
                       max_wall_hz: float | None = None) -> dict:
    """Run the simulator to completion against a live agent; returns the run's files, parsed.
    `sim_rc` is None when the simulator did not finish within `timeout_s` (default: the demo's,
    from the cycles and speed-up). `max_wall_hz`: the simulator's stream cap
    (default: its own)."""
    if max_wall_hz is not None:
        extra_sim = [*extra_sim, "--max-wall-hz", f"{max_wall_hz:g}"]
    if timeout_s is None:
        timeout_s = default_timeout_s(cycles, speedup)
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


def finished_run(run_dir: Path, **kwargs) -> dict:
    """run_demo_processes; the test fails, with the simulator's log, unless the simulator finished
    its cycles."""
    run = run_demo_processes(run_dir, **kwargs)
    reason = unfinished_reason(run)
    if reason is not None:
        pytest.fail(reason, pytrace=False)
    return run
