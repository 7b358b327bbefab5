"""The agent's own dead reckoning on the simulator's ArduSub navigation, in one process.

As a real ArduSub without velocity aiding reports underwater: LOCAL_POSITION_NED stops,
VFR_HUD.airspeed is the last GPS-aided ground speed (frozen). The agent must notice, dead-reckon
from the heading and a through-water speed (the mapped throttle, or a DVL's water track), and
see every surfacing. Truth: the simulator's true drift of each dive. The simulated autopilot
and the agent's core are wired message by message (tests.support.harness), the agent's clock
running 500x slower than the simulator's as a live agent's beside a simulator at 500x: what is
checked does not depend on how fast this machine is.
"""

from __future__ import annotations

import logging

import numpy as np

from agent.core.config import AgentConfig
from agent.tools.demo import SURFACE_S, drift_error_m, nearest_truth_cycle, truth_cycles
from sim.config import SimConfig
from tests.support.harness import Harness

# Own dead reckoning is as good as its samples: at the default test cadence (heading every 10 s
# of simulated time, throttle and DVL every 20 s) a start or stop of the thruster is placed only
# to +-10 s, i.e. +-10 m at 1 m/s per dive end. A real ArduSub streams ATTITUDE and VFR_HUD at
# several Hz; these runs stream 4x denser (every 2.5 s / 5 s of simulated time) on 3 km legs.
SPEEDUP = 500.0
WALL_HZ = 200.0       # the stream cap at 500x: heading every 2.5 s of simulated time
# The simulator's forward throttle: speed = 2 m/s x sqrt(throttle / 100), 0 when not propelled.
SIM_THROTTLE_MAP = [[t, 2.0 * (t / 100.0) ** 0.5] for t in (0, 1, 4, 9, 16, 25, 36, 49, 64, 81, 100)]


def ardusub_run(caplog, detector: dict, **sim) -> tuple[list[tuple[dict, dict]], str]:
    """Four cycles of a 3 km square in the default double gyre: (agent cycle, truth cycle) pairs
    matched by the surfacing fix, and the agent's log."""
    config = SimConfig(speedup=SPEEDUP, dt_s=1.0, max_wall_hz=WALL_HZ, square_m=3000.0, surface_s=SURFACE_S,
                       cycles=4, seed=0, autostart="heartbeat", nav="ardusub", **sim)
    with caplog.at_level(logging.INFO, logger="driftnav"):
        h = Harness(config, AgentConfig(log_dir=None, detector=detector), rate=SPEEDUP).run()
    truth = h.ap.truth_document()
    pairs = []
    for c in h.agent.cycles:
        tc, off_s = nearest_truth_cycle(c["surface_time_s"], truth)
        assert off_s < 30.0, (c, tc)
        pairs.append((c, tc))
    assert len(pairs) == len(truth_cycles(truth)) >= 4
    assert len({tc["index"] for _, tc in pairs}) == len(pairs)
    return pairs, caplog.text


def test_ardusub_nav_own_dead_reckoning(caplog):
    """Heading and the mapped throttle (zero while the vehicle rises unpropelled), never the
    frozen ground speed in VFR_HUD."""
    pairs, log = ardusub_run(caplog, {"throttle_speed_map": SIM_THROTTLE_MAP})
    assert all(c["dr_source"] == "own" for c, _ in pairs)
    errors = np.array([drift_error_m(c, tc) for c, tc in pairs])
    assert np.all(errors < 15.0), errors
    assert log.count("(throttle)") >= len(pairs)
    assert "LOCAL_POSITION_NED" in log or "EKF" in log


def test_ardusub_with_a_dvl_and_no_config_measures_every_drift_within_15_m(caplog):
    """Plus a DVL's water track (VISION_POSITION_DELTA): with no config the agent picks the DVL,
    never a ground speed, and gets the drift of every leg of the square."""
    pairs, log = ardusub_run(caplog, {}, dvl=True)
    errors = np.array([drift_error_m(c, tc) for c, tc in pairs])
    assert np.all(errors < 15.0), errors
    assert log.count("(dvl)") >= len(pairs)      # each own-DR dive says it used the DVL
