"""Shared fixtures: one real demo run (simulator + agent processes over UDP loopback) per session."""

from __future__ import annotations

from agent.core.blas import one_blas_thread

one_blas_thread()   # before any test module loads numpy (BLAS reads the caps once, at load)

import pytest  # noqa: E402

from tests.support.demo import adaptive_demo, run_demo_processes  # noqa: F401  (run_demo_processes: re-exported)


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory) -> dict:
    """A 6-cycle demo in the double gyre, `--nav dr`, at the fastest speed-up the agent keeps up
    with (tests.support.demo): keys truth_data, summary_data, mcap, mcaps, agent_log_text,
    sim_rc, agent_rc, speedup, tries and the paths of `agent.tools.demo.start_processes`. Fails
    (erroring every test that uses it, with the reason) when the simulator did not finish or
    completed no cycle."""
    return adaptive_demo(tmp_path_factory.mktemp("demo"), cycles=6)
