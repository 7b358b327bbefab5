"""The inertial term's latitude: taken from the agent's frame origin when not configured.

Truth: the inertial period worked by hand, 2 pi / (2 Omega sin|lat|) at the simulator's EKF
origin, and an estimator configured with that latitude explicitly and fed the same cycles.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.core.config import AgentConfig
from agent.core.estimator_config import EstimatorConfig
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.time_factors import Oscillation
from agent.recording.channels import TOPIC_CYCLE, cycle_from_record
from agent.recording.readers import iter_mcap_json
from tests.support.harness import THINNED, Harness, recorded_run, sim_config

OMEGA_RADPS = 7.2921e-5     # Earth's rotation rate
SIM = sim_config(flow="inertial", flow_params=dict(speed_mps=0.15), square_m=3000.0, cycles=3)


def _inertial_periods(estimator) -> list[float]:
    terms = getattr(estimator.gp_.kernel, "terms", ())
    return [t.time.period_s for t in terms if getattr(t, "label", "") == "inertial" and isinstance(t.time, Oscillation)]


def _run(estimator_options: dict, mcap_path=None) -> Harness:
    cfg = AgentConfig(log_dir=None, learn_every=0, detector=THINNED,
                      estimator=EstimatorConfig.from_options(estimator_options))
    if mcap_path is None:
        h = Harness(SIM, cfg)
        h.run()
    else:
        h = recorded_run(SIM, cfg, mcap_path)
    assert len(h.agent.cycles) >= 2, h.agent.dropped
    return h


def test_inertial_latitude_defaults_to_the_frame_origin(tmp_path):
    h = _run({"time_model": "se", "constituents": ["inertial"]}, tmp_path / "run.mcap")
    lat = h.agent.frame.lat0_deg
    assert lat == pytest.approx(SIM.origin_lat_deg, abs=1e-6)   # the simulator's EKF origin
    assert h.bed.worker.latitude_deg == lat
    by_hand = 2 * math.pi / (2 * OMEGA_RADPS * abs(math.sin(math.radians(lat))))
    assert _inertial_periods(h.bed.estimator) == [pytest.approx(by_hand, rel=1e-12)]
    assert by_hand / 3600 == pytest.approx(21.5, abs=0.1)       # 21.5 h at 33.8 S
    # the same estimate as an estimator told that latitude, fed the same cycles (as recorded)
    explicit = CurrentEstimator(time_model="se", constituents=("inertial",), latitude_deg=lat, learn_every=0)
    records = [rec for _, rec in iter_mcap_json(tmp_path / "run.mcap", TOPIC_CYCLE)]
    assert len(records) == len(h.agent.cycles)
    for rec in records:
        explicit.add_cycle(cycle_from_record(rec["track"]))
    pts = np.array([[0.0, 0.0], [1500.0, -800.0]])
    t = h.bed.estimator.latest_time_s_
    for a, b in zip(h.bed.estimator.predict(pts, t), explicit.predict(pts, t)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_a_configured_latitude_is_kept():
    h = _run({"time_model": "se", "constituents": ["inertial", "M2"], "latitude_deg": 43.0})
    assert h.bed.worker.latitude_deg == 43.0
    by_hand = 2 * math.pi / (2 * OMEGA_RADPS * math.sin(math.radians(43.0)))
    assert _inertial_periods(h.bed.estimator) == [pytest.approx(by_hand, rel=1e-12)]
