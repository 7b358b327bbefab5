"""Shared fixtures: the demo's mission recorded in one process, once per session."""

from __future__ import annotations

import os

from agent.core.blas import one_blas_thread

one_blas_thread()   # before any test module loads numpy (BLAS reads the caps once, at load)

import pytest  # noqa: E402

from tests.support.harness import demo_recording  # noqa: E402


@pytest.fixture(scope="session")
def sim_recording(tmp_path_factory) -> dict:
    """The demo's 6-cycle mission in the double gyre, flown by the pure simulated autopilot
    against the agent's core and recorded as the live agent records it
    (`tests.support.harness.demo_recording`): keys mcap, truth_data, summary_data, log_dir,
    config_toml. No processes, no clock: the same recording on any machine at any load. Made
    once per run: parallel workers (pytest-xdist) read the one the first of them made."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent                          # the run's directory, above each worker's own
    return demo_recording(base / "sim-recording")
