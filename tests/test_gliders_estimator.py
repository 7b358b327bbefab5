"""Glider readers feed the estimator as they are: cycles it accepts, a forecast, a skill report."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimation.estimator import CurrentEstimator, validate_cycle
from agent.recording.gliders import open_glider
from agent.recording.skill import dive_forecasts, forecast_skill
from sim.gliderlogs import simulate_mission, write_ioos_profiles, write_seaglider_mission


def test_seaglider_mission_through_the_estimator_and_skill_report(tmp_path):
    sim = simulate_mission(n_dives=6, seed=8)
    write_seaglider_mission(tmp_path, sim)
    m = open_glider(tmp_path)
    est = CurrentEstimator()
    predicted = []
    for k, d in enumerate(m.dives):
        validate_cycle(d.cycle)
        result = est.add_cycle(d.cycle)
        predicted.append(None if k == 0 else result.predicted_drift_en_m)
    rep = forecast_skill(dive_forecasts([d.dive for d in m.dives], [d.duration_s for d in m.dives],
                                        [d.drift_en_m for d in m.dives], predicted,
                                        [d.onboard_forecast_en_mps for d in m.dives]))
    assert rep.n_dives == len(m.dives) - 1 and rep.onboard_rms_m is not None
    mean_drift_m = np.mean([np.linalg.norm(d.drift_truth_en_m) for d in sim.dives])
    # A near-steady current learned from the earlier dives: forecasts within 10 % of a ~1.4 km drift.
    assert rep.driftnav_rms_m < 0.1 * mean_drift_m
    assert rep.line().startswith("next-dive drift forecast RMS: driftnav ")


def test_ioos_measurements_feed_the_estimator(tmp_path):
    pytest.importorskip("h5netcdf", reason="the NetCDF 4 test files are written with h5netcdf")
    sim = simulate_mission(n_dives=5, seed=2)
    write_ioos_profiles(tmp_path, sim)
    m = open_glider(tmp_path)
    est = CurrentEstimator()
    est.add_current_measurements(m.measurements.en_m, m.measurements.current_en_mps, 0.01)
    mean, _ = est.predict(m.measurements.en_m[2:3])
    assert np.linalg.norm(mean[0] - m.measurements.current_en_mps[2]) < 0.02
