"""End to end: the real simulator process and the real agent process over UDP loopback.

Checked against the simulator's ground truth (its --truth JSON), never against the agent's
own numbers: every surfacing is detected, drifts match the true drifts, the estimated field
converges on the true field, and compensated legs land closer than the same legs flown
uncompensated in the true current (the simulator's own physics, `sim.vehicle`).
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.tools.demo import drift_error_m, nearest_truth_cycle, score, truth_cycles
from tests.conftest import run_demo_processes

pytestmark = pytest.mark.slow


def matched(summary: dict, truth: dict) -> list[tuple[dict, dict]]:
    """(agent cycle, truth cycle) pairs, matched by the surfacing fix time (the same boot clock)."""
    pairs = []
    for c in summary["cycles"]:
        tc, off_s = nearest_truth_cycle(c["surface_time_s"], truth)
        assert off_s < 30.0, (c, tc)
        pairs.append((c, tc))
    return pairs


def drift_errors_m(pairs) -> np.ndarray:
    return np.array([drift_error_m(c, tc) for c, tc in pairs])


def test_demo_run_detects_every_cycle_and_steers_better(demo_run):
    assert demo_run["sim_rc"] == 0, demo_run["sim_log"].read_text()[-2000:]
    assert demo_run["agent_rc"] == 0, demo_run["agent_log_text"][-2000:]
    truth, summary = demo_run["truth_data"], demo_run["summary_data"]
    assert truth["finished"] and len(truth_cycles(truth)) >= 6
    # every surfacing detected, once
    pairs = matched(summary, truth)
    assert len(summary["cycles"]) == len(truth_cycles(truth))
    assert len({tc["index"] for _, tc in pairs}) == len(pairs)
    assert all(c["dr_source"] == "autopilot" for c, _ in pairs)
    errors = drift_errors_m(pairs)
    assert np.all(errors < 20.0), errors
    # uploads: one per surfacing after the first, all accepted by the simulator
    uploads = summary["uploads"]
    assert len(uploads) >= len(pairs) - 1 and all(u["ok"] for u in uploads), uploads
    # the simulator flew the compensated aims it was sent
    for u in uploads:
        assert any(a["seq"] for a in u["aims"])

    scored = score(demo_run["mcap"], truth)
    rows = scored["rows"]
    field = np.array([r["field_error"] for r in rows])
    assert field[-1] < 0.5 * field[0] and field[-1] < 0.1, field
    assert np.all(field[3:] < field[0]), field
    # At 2000x the vehicle stays at the surface for 0.3 s of wall time; on a busy machine an
    # upload can land after the next dive began, so that leg flies uncompensated.
    comp = [r for r in rows if r.get("compensated")]
    assert len(comp) >= len(rows) // 2, rows
    miss = np.array([r["miss_m"] for r in comp])
    uncomp = np.array([r["uncompensated_miss_m"] for r in comp])
    assert np.median(miss) < 0.5 * np.median(uncomp), (miss, uncomp)
    assert np.all(miss[1:] < uncomp[1:]), (miss, uncomp)


def test_ardusub_nav_own_dead_reckoning(tmp_path):
    """ArduSub without velocity aiding stops LOCAL_POSITION_NED underwater: the agent must
    notice and dead-reckon itself from heading and speed, and still see every surfacing."""
    run = run_demo_processes(tmp_path, cycles=6, nav="ardusub")
    assert run["sim_rc"] == 0 and run["agent_rc"] == 0, run["agent_log_text"][-2000:]
    truth, summary = run["truth_data"], run["summary_data"]
    pairs = matched(summary, truth)
    assert len(pairs) == len(truth_cycles(truth)) >= 6
    assert all(c["dr_source"] == "own" for c, _ in pairs)
    errors = drift_errors_m(pairs)
    assert np.all(errors < 50.0), errors
    assert "LOCAL_POSITION_NED" in run["agent_log_text"] or "EKF" in run["agent_log_text"]
