"""End to end: the real simulator process and the real agent process over UDP loopback.

Checked against the simulator's ground truth (its --truth JSON), never against the agent's
own numbers: every surfacing is detected, drifts match the true drifts, the estimated field
converges on the true field, plans go over the real link and land (or the agent says why not),
and a replay of the live agent's MCAP gives its cycles again.

Each run goes at one speed-up and nothing here depends on the agent keeping up with it
(tests.support.demo): how many legs fly compensated does, so what compensation buys is checked
in one process (tests/test_demo_truth.py); a simulator that did not finish fails the test with
that reason.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.shell.replay import replay
from agent.tools.demo import drift_error_m, nearest_truth_cycle, score, truth_cycles, verdict_failures, wall_hz
from tests.support.demo import finished_run

pytestmark = pytest.mark.slow

SHORT_LEGS = ["--square-km", "3"]
DEMO_SPEEDUP = 1000.0
DEMO_WALL_HZ = wall_hz(DEMO_SPEEDUP)   # the simulator's stream cap: the demo's telemetry cadence in simulated time
DEMO_CYCLES = 5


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


def test_demo_run_detects_every_cycle_and_steers_better(tmp_path):
    """The demo's processes on 3 km legs. "Steers better": every leg that flew a compensated aim
    lands closer than the same leg flown straight; how many do depends on this machine's load."""
    run = finished_run(tmp_path, cycles=DEMO_CYCLES, speedup=DEMO_SPEEDUP, max_wall_hz=DEMO_WALL_HZ,
                       extra_sim=SHORT_LEGS)
    assert run["agent_rc"] == 0, run["agent_log_text"][-2000:]
    truth, summary = run["truth_data"], run["summary_data"]
    assert truth["finished"] and len(truth_cycles(truth)) >= DEMO_CYCLES
    # every surfacing detected, once
    pairs = matched(summary, truth)
    assert len(summary["cycles"]) == len(truth_cycles(truth))
    assert len({tc["index"] for _, tc in pairs}) == len(pairs)
    assert all(c["dr_source"] == "autopilot" for c, _ in pairs)
    errors = drift_errors_m(pairs)
    assert np.all(errors < 20.0), errors
    # uploads: a plan is made at every surfacing after the first; each one lands (maybe after
    # retries) or the agent says why not: replaced by a newer plan (a busy machine can make a
    # plan late for its surface window), superseded or abandoned. The simulator stops a minute
    # of simulated time after the last surfacing, so that plan has nowhere to land.
    last_s = max(c["surface_time_s"] for c, _ in pairs)
    uploads = [u for u in summary["uploads"] if u["time_s"] < last_s - 1.0]
    plans: dict[float, bool] = {}
    for u in uploads:
        plans[u["time_s"]] = plans.get(u["time_s"], False) or bool(u["ok"])
    landed = [t for t, ok in plans.items() if ok]
    text = run["agent_log_text"]
    explained = sum(text.count(s) for s in ("replaced by a newer one", "superseded by a newer one", "abandoned"))
    assert landed and len(landed) + explained >= len(pairs) - 2, (summary["uploads"], text[-3000:])
    for u in uploads:
        if u["ok"]:
            assert any(a["seq"] for a in u["aims"])
    # the live agent ran its estimates on a worker thread and took their results when they came;
    # a replay runs them inline: the same cycles
    keys = set(summary["cycles"][0]) - {"update_ms"}
    assert [{k: c[k] for k in keys} for c in replay(run["mcap"], progress=False).cycles] == \
        [{k: c[k] for k in keys} for c in summary["cycles"]]

    rows = score(run["mcap"], truth)["rows"]
    field = np.array([r["field_error"] for r in rows])
    assert field[-1] < 0.5 * field[0] and field[-1] < 0.1, field
    assert np.all(field[2:] < field[0]), field
    comp = [r for r in rows if r.get("compensated")]
    miss = np.array([r["miss_m"] for r in comp])
    uncomp = np.array([r["uncompensated_miss_m"] for r in comp])
    assert np.all(miss < uncomp), (miss, uncomp)


def _truth(n_cycles: int, moved: bool = True) -> dict:
    route = [[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0]]
    cycles = [{"index": k, "closed": True, "first_fix_time_s": 100.0 * (k + 1), "seq": 1 + k % 2,
               "aim_en_m": [route[1 + k % 2][0] + (50.0 if moved and k else 0.0), route[1 + k % 2][1]]}
              for k in range(n_cycles)]
    return {"cycles": cycles, "route_en_m": route}


def test_demo_verdict_names_what_is_missing():
    truth = _truth(4)
    live = [{"index": k, "surface_time_s": 100.0 * (k + 1), "update_ms": 5.0} for k in range(4)]
    replayed = [dict(c, update_ms=9.0) for c in live]                  # host timings may differ
    rows = [{"compensated": k > 0} for k in range(4)]
    assert verdict_failures(truth, live, replayed, rows, True) == []
    assert verdict_failures(truth, live[:3], replayed[:3], rows, True) == ["the agent detected 3 of 4 surfacings"]
    assert verdict_failures(truth, live, replayed, [{"compensated": False}] * 4, True) == \
        ["no leg flew a compensated aim"]
    empty = verdict_failures(_truth(0), [], [], [], False)
    assert "the simulator did not finish its cycles" in empty and "the simulator completed no cycle" in empty
    assert any("nothing to compare" in r for r in empty)
    assert verdict_failures(truth, live, [dict(c, drift_east_m=1.0) for c in live], rows, True) == \
        ["the replay of the MCAP does not reproduce the live cycles"]
