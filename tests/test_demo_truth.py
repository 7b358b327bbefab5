"""The demo's scoring: in a field that changes in time the simulator's truth carries the field
at every cycle's fix, and each cycle's estimate is scored against the field at its own fix; on
the demo's own mission the score shows the field learned and the legs steered closer."""

from __future__ import annotations

import copy
import json
import logging

import numpy as np

from agent.core.config import AgentConfig
from agent.core.estimator_config import EstimatorConfig, PriorConfig
from agent.tools.demo import cycle_row, score, truth_cycles
from sim.config import make_flow
from tests.support.harness import THINNED, Harness, recorded_run, sim_config


def test_a_tidal_run_is_scored_against_the_field_at_each_fix(tmp_path):
    sim = sim_config(cycles=3, tide_mps=0.3, tide_constituents=("M2",))
    config = AgentConfig(log_dir=None, learn_every=0, detector=THINNED,
                         estimator=EstimatorConfig(prior=PriorConfig(time_model="se", constituents=("M2",))))
    h = recorded_run(sim, config, tmp_path / "run.mcap")
    truth = json.loads(json.dumps(h.ap.truth_document()))      # as the demo reads it from the file
    flow, g = make_flow(sim), truth["grid"]
    east, north = np.meshgrid(g["east_m"], g["north_m"])
    points = np.column_stack([east.ravel(), north.ravel()])
    cycles = truth_cycles(truth)
    assert len(cycles) == 3 and not truth["steady"]
    for c in cycles:    # the simulator's own field at that fix (to the file's 1e-9 rounding)
        w = flow.velocity(points, c["first_fix_time_s"])
        np.testing.assert_allclose(np.array(c["grid_at_fix"]["east_mps"]).ravel(), w[:, 0], atol=1e-8)
        np.testing.assert_allclose(np.array(c["grid_at_fix"]["north_mps"]).ravel(), w[:, 1], atol=1e-8)
    assert not np.allclose(cycles[0]["grid_at_fix"]["east_mps"], cycles[1]["grid_at_fix"]["east_mps"])
    errors = [r["field_error"] for r in score(tmp_path / "run.mcap", truth)["rows"]]
    # each cycle's error is the one a truth holding only that cycle's field gives
    for k, c in enumerate(cycles):
        alone = copy.deepcopy(truth)
        alone["grid"] |= c["grid_at_fix"]
        for other in alone["cycles"]:
            other.pop("grid_at_fix", None)
        assert score(tmp_path / "run.mcap", alone)["rows"][k]["field_error"] == errors[k]


def test_a_steady_run_has_one_grid():
    h = Harness(sim_config(cycles=1)).run()
    truth = h.ap.truth_document()
    assert truth["steady"] and all("grid_at_fix" not in c for c in truth["cycles"])


def test_the_demo_mission_learns_the_field_and_steers_better(sim_recording, caplog):
    """The demo's mission in one process, where every plan lands while the vehicle is at the
    surface: the estimate converges on the simulator's field, every leg after the first flies
    a compensated aim, and each lands closer than the same leg flown straight at its target
    in the true current (the simulator's own flight of it)."""
    with caplog.at_level(logging.DEBUG):
        rows = score(sim_recording["mcap"], sim_recording["truth_data"], verbose=False)["rows"]
    # the demo's scoring replay says nothing unless asked (-v), not even the warnings the live
    # agent gave (the demo relays those from its log as they happen)
    assert not [r for r in caplog.records if r.levelno < logging.ERROR], caplog.records[:3]
    assert len(rows) == len(truth_cycles(sim_recording["truth_data"])) == 6
    # the rows the demo prints as the run goes, from the agent's summary, are the scored ones
    live = [cycle_row(rec, sim_recording["truth_data"]) for rec in sim_recording["summary_data"]["cycles"]]
    assert live == [{k: r[k] for k in live_row} for r, live_row in zip(rows, live)]
    assert [r["cycle"] for r in rows] == [c["index"] for c in sim_recording["summary_data"]["cycles"]]
    field = np.array([r["field_error"] for r in rows])
    assert field[-1] < 0.5 * field[0] and field[-1] < 0.1, field
    assert np.all(field[3:] < field[0]), field
    assert [r["compensated"] for r in rows] == [False] + [True] * 5, rows
    miss = np.array([r["miss_m"] for r in rows[1:]])
    uncomp = np.array([r["uncompensated_miss_m"] for r in rows[1:]])
    assert np.median(miss) < 0.5 * np.median(uncomp), (miss, uncomp)
    assert np.all(miss < uncomp), (miss, uncomp)
