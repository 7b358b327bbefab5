"""The demo as it happens (agent.tools.demo_live): the time compression chosen from how far the
agent lags, and the run followed from the files its two processes write — each cycle reported
once, as soon as the agent's summary holds it, numbered as the summary numbers it.

Truth: the surface window's arithmetic (SURFACE_S / speed-up of wall time), and the shared
recording's own truth and summary written out step by step as the simulator and the agent
write them (whole-file replacements). Times are arguments, never the clock.
"""

from __future__ import annotations

import json
import os

import pytest

from agent.tools.demo import (LAG_MARGIN, MAX_DEMO_SPEEDUP, MAX_STEP_DOWN, MIN_DEMO_SPEEDUP, SURFACE_S, cycle_row,
                              next_speedup, row_line, speedup_for_lag)
from agent.tools.demo_live import FIRST_PLAN_WAIT_S, RunWatch


@pytest.mark.parametrize("lag_s", [0.05, 0.29, 0.31, 0.85, 2.6, 4.0, 9.0, 29.0, 31.0, 600.0])
def test_the_chosen_speedup_gives_the_plan_its_margin(lag_s):
    """The surface window at the chosen speed-up holds LAG_MARGIN times the lag, and is not
    needlessly longer (within the two-digit rounding), inside the demo's bounds."""
    s = speedup_for_lag(lag_s)
    assert MIN_DEMO_SPEEDUP <= s <= MAX_DEMO_SPEEDUP
    fastest = SURFACE_S / (LAG_MARGIN * lag_s)        # the speed-up whose window is exactly the margin
    if s == MAX_DEMO_SPEEDUP:
        assert fastest >= MAX_DEMO_SPEEDUP
    elif s == MIN_DEMO_SPEEDUP:
        assert fastest <= 1.1 * MIN_DEMO_SPEEDUP
    else:
        assert SURFACE_S / s >= LAG_MARGIN * lag_s and s >= 0.9 * fastest


@pytest.mark.parametrize("lag_s", [0.05, 0.85, 2.6, 22.8, 600.0])
@pytest.mark.parametrize("speedup", [1000.0, 250.0, 40.0, MIN_DEMO_SPEEDUP])
def test_each_new_try_is_slower_by_a_bounded_step(lag_s, speedup):
    """A lag measured while the agent was behind on 1000x telemetry overstates the lag at a
    lower speed-up: the next try is never faster, at most MAX_STEP_DOWN slower, and no slower
    than the lag asks."""
    nxt = next_speedup(lag_s, speedup)
    assert MIN_DEMO_SPEEDUP <= nxt <= speedup
    assert nxt >= min(speedup, speedup_for_lag(lag_s)) and (nxt >= speedup / MAX_STEP_DOWN or nxt == MIN_DEMO_SPEEDUP)
    if speedup_for_lag(lag_s) >= speedup:
        assert nxt == speedup                              # the plan landed in time: keep the speed-up


def _replace_json(path, doc) -> None:
    """As the simulator and the agent write their files: a new file replacing the old whole."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)


def test_a_run_is_followed_from_its_files(sim_recording, tmp_path):
    truth, summary = sim_recording["truth_data"], sim_recording["summary_data"]
    paths = {"truth": tmp_path / "truth.json", "summary": tmp_path / "summary.json", "agent_log": tmp_path / "agent.log"}
    watch = RunWatch(paths)
    assert watch.poll(0.0) == [] and watch.plan_lag_s(0, 0.0) is None      # nothing written yet

    def upto(k: int, now_s: float) -> list[dict]:
        """The files as they are once the simulator closed cycle k-1 and the agent reported it."""
        _replace_json(paths["truth"], dict(truth, cycles=truth["cycles"][:k]))
        _replace_json(paths["summary"], dict(summary, cycles=summary["cycles"][:k]))
        return watch.poll(now_s)

    assert upto(1, 10.0) == summary["cycles"][:1]
    assert watch.poll(10.2) == []                                  # each cycle once
    with open(paths["agent_log"], "a") as log:
        log.write("10:00:00 INFO    driftnav.core: waypoints uploaded: 3 moved (#2 1395 m), heading for #2\n")
        log.write("10:00:00 WARNING driftnav.shell.link: link: falling behind on udpin:127.0.0.1:5: handling "
                  "packets 1.0 s after they arrived\n")
        log.write("10:00:00 INFO    driftnav.core: waypoints upl")           # a line still being written
    assert watch.poll(10.5) == [] and watch.plan_lag_s(0, 10.5) == pytest.approx(0.5)
    # the agent's warnings, to relay as they happen; its info lines are not among them
    assert watch.problems == ["warning: link: falling behind on udpin:127.0.0.1:5: handling packets 1.0 s after "
                              "they arrived"]
    # two writes in quick succession (one tick of the file clock): both seen
    assert upto(2, 11.0) == summary["cycles"][1:2]
    assert upto(3, 11.0) == summary["cycles"][2:3]
    # cycle 1's plan has not been logged: no lag yet, then the time waited once that is long
    assert watch.plan_lag_s(1, 11.5) is None
    assert watch.plan_lag_s(1, 11.0 + FIRST_PLAN_WAIT_S) == pytest.approx(FIRST_PLAN_WAIT_S)
    with open(paths["agent_log"], "a") as log:
        log.write("oaded: 2 moved\n10:00:02 ERROR   driftnav.core: compensated plan of t=9243.4 s abandoned after "
                  "3 attempts\n")
    watch.poll(12.0)
    assert watch.plan_lag_s(1, 12.0) == pytest.approx(1.0) and len(watch.plans_wall_s) == 3
    assert watch.problems[-1] == "error: compensated plan of t=9243.4 s abandoned after 3 attempts"
    rest = upto(len(summary["cycles"]), 13.0)
    assert [c["index"] for c in watch.cycles] == list(range(len(summary["cycles"]))) == \
        [c["index"] for c in summary["cycles"][:3] + rest]


def test_each_row_is_numbered_as_the_summary(sim_recording):
    truth = sim_recording["truth_data"]
    for rec in sim_recording["summary_data"]["cycles"]:
        row = cycle_row(rec, truth)
        assert row["cycle"] == rec["index"] and row_line(row).split()[0] == str(rec["index"])
