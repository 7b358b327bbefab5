"""Shared fixtures: one real demo run (simulator + agent processes over UDP loopback) per session."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from agent.tools.demo import start_processes, stop_agent


def run_demo_processes(run_dir: Path, *, cycles: int, nav: str = "dr", speedup: float = 2000.0, seed: int = 0,
                       extra_sim=(), extra_agent=(), timeout_s: float = 150.0) -> dict:
    """Run the simulator to completion against a live agent; returns the run's files, parsed."""
    agent, sim, paths = start_processes(run_dir, cycles=cycles, seed=seed, speedup=speedup, nav=nav,
                                        extra_sim=list(extra_sim), extra_agent=list(extra_agent))
    try:
        sim_rc = sim.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim_rc = None
    agent_rc = stop_agent(agent)
    mcaps = sorted(run_dir.glob("driftnav-*.mcap"))
    out = dict(paths, sim_rc=sim_rc, agent_rc=agent_rc, mcaps=mcaps, mcap=mcaps[0] if mcaps else None)
    out["truth_data"] = json.loads(paths["truth"].read_text()) if paths["truth"].exists() else None
    out["summary_data"] = json.loads(paths["summary"].read_text()) if paths["summary"].exists() else None
    out["agent_log_text"] = paths["agent_log"].read_text()
    return out


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory) -> dict:
    """A 6-cycle demo in the double gyre, `--nav dr`: keys truth_data, summary_data, mcap, mcaps,
    agent_log_text, sim_rc, agent_rc and the paths of `agent.demo.start_processes`."""
    return run_demo_processes(tmp_path_factory.mktemp("demo"), cycles=6)
