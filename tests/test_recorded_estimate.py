"""The estimate rebuilt from a recording's cycle records equals the live one, also when the dives
were dead-reckoned at a nominal speed (which makes the live agent learn a speed scale).

Truth: four synthetic dives N, W, E, S in a uniform current, flown at half the nominal speed
the dead reckoning assumed; the drift of each is exactly what the current and the speed error
did, so the current and the speed scale (0.5) are known.
"""

from __future__ import annotations

import numpy as np

from agent.agentcore.inputs import FrameGiven
from agent.core.config import AgentConfig
from agent.core.geo import LocalFrame
from agent.core.records import Cycle
from agent.detection import Surfaced
from agent.recording import channels
from agent.recording.recorder import Recorder
from agent.shell.replay import recorded_estimate
from tests.support.agent_bed import AgentBed

CURRENT_EN_MPS = np.array([-0.3, 0.0])
NOMINAL_MPS, TRUE_MPS = 1.0, 0.5
DIVE_S, STEP_S, SURFACE_S = 180.0, 10.0, 60.0
HEADINGS_DEG = (0.0, 270.0, 90.0, 180.0)


def _dives(frame: LocalFrame):
    """Surfaced events of four dives; each starts at the previous surfacing fix."""
    start_en, t0, events = np.zeros(2), 100.0, []
    for heading in HEADINGS_DEG:
        unit = np.array([np.sin(np.radians(heading)), np.cos(np.radians(heading))])
        t = np.arange(0.0, DIVE_S + STEP_S / 2, STEP_S)
        dr = start_en + NOMINAL_MPS * t[:, None] * unit
        fix = start_en + DIVE_S * (TRUE_MPS * unit + CURRENT_EN_MPS)
        cycle = Cycle(t0 + t, dr, fix, start_std_m=3.0, fix_std_m=3.0)
        (flat, flon), (dlat, dlon) = frame.to_latlon(fix[None, :]), frame.to_latlon(dr[-1:])
        events.append(Surfaced(cycle, "own", float(flat[0]), float(flon[0]), float(dlat[0]), float(dlon[0]), 1.0, 10,
                               speed_source="nominal", speed_mps=NOMINAL_MPS))
        start_en, t0 = fix, t0 + DIVE_S + SURFACE_S
    return events


def test_rebuilt_estimate_learns_the_speed_scale_of_nominal_speed_dives(tmp_path):
    now = [0]
    rec = Recorder(tmp_path, metadata={}, time_ns=lambda: now[0])
    for name, schema in channels.SCHEMAS.items():
        rec.register_schema(name, schema)
    bed = AgentBed(AgentConfig(log_dir=None, passive=True), recorder=rec, clock=lambda: now[0] / 1e9, steering=False)
    frame = LocalFrame(44.0, -30.0)
    bed.runner.run(bed.core.handle(FrameGiven(frame), 0))
    events = _dives(frame)
    for ev in events:
        now[0] = int(ev.cycle.surface_time_s * 1e9)
        bed.surfaced(ev)
    rec.close()
    last_fix = events[-1].cycle.fix_en_m[None, :]
    live_mean, _ = bed.estimator.predict(last_fix)
    assert np.allclose(live_mean[0], CURRENT_EN_MPS, atol=0.02), live_mean
    assert abs(bed.estimator.hyperparameters_["speed_scale"] - TRUE_MPS / NOMINAL_MPS) < 0.02

    rebuilt = recorded_estimate(tmp_path)
    assert len(rebuilt.cycles) == len(events)
    mean, _ = rebuilt.estimator.predict(last_fix)
    assert np.allclose(mean, live_mean, atol=1e-6), (mean, live_mean)
    assert abs(rebuilt.estimator.hyperparameters_["speed_scale"] - TRUE_MPS / NOMINAL_MPS) < 0.02
