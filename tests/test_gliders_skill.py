"""Forecast skill report: per-dive errors and RMS for driftnav, persistence and the onboard estimate."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.recording.skill import dive_forecasts, forecast_skill


def test_persistence_against_a_hand_computation():
    # Dive 1: drift (300, 0) m in 3000 s -> DAC (0.1, 0).  Dive 2 lasts 2000 s and drifted (100, 100):
    # persistence forecasts (0.1*2000, 0) = (200, 0), error |(100, -100)| = 141.42 m.
    # Dive 2's DAC = (0.05, 0.05); dive 3 lasts 4000 s, drifted (0, 400): persistence (200, 200),
    # error |(200, -200)| = 282.84 m.  RMS = sqrt((141.42^2 + 282.84^2) / 2) = sqrt(50000) = 223.61 m.
    f = dive_forecasts([1, 2, 3], [3000.0, 2000.0, 4000.0], [[300, 0], [100, 100], [0, 400]],
                       [None, np.array([100.0, 90.0]), np.array([0.0, 380.0])],
                       onboard_current_en_mps=[None, np.array([0.1, 0.0]), np.array([0.0, 0.0])])
    rep = forecast_skill(f)
    assert rep.dives == (2, 3)
    assert rep.persistence_error_m == pytest.approx((math.sqrt(20000.0), math.sqrt(80000.0)))
    assert rep.persistence_rms_m == pytest.approx(math.sqrt(50000.0))
    assert rep.driftnav_error_m == pytest.approx((10.0, 20.0))
    assert rep.driftnav_rms_m == pytest.approx(math.sqrt(250.0))
    # Onboard: dive 2 (0.1, 0) * 2000 = (200, 0) -> 141.42; dive 3 (0, 0) -> 400.
    assert rep.onboard_error_m == pytest.approx((math.sqrt(20000.0), 400.0))
    assert rep.onboard_rms_m == pytest.approx(math.sqrt((20000.0 + 160000.0) / 2))
    assert rep.line() == "next-dive drift forecast RMS: driftnav 16 m, persistence 224 m, onboard 300 m (2 dives)"
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["n_dives"] == 2 and d["rms_m"]["persistence"] == pytest.approx(math.sqrt(50000.0))
    assert d["dives"][0] == {"dive": 2, "driftnav_error_m": pytest.approx(10.0),
                             "persistence_error_m": pytest.approx(math.sqrt(20000.0)),
                             "onboard_error_m": pytest.approx(math.sqrt(20000.0))}


def test_onboard_missing_on_a_scored_dive_is_na():
    f = dive_forecasts([1, 2, 3], [1000.0] * 3, [[10, 0], [20, 0], [30, 0]],
                       [None, np.zeros(2), np.zeros(2)], onboard_current_en_mps=[None, None, np.zeros(2)])
    rep = forecast_skill(f)
    assert rep.onboard_rms_m is None and rep.line().endswith("onboard n/a (2 dives)")
    assert rep.onboard_error_m == (None, 30.0)


def test_persistence_is_exact_for_a_steady_current():
    T = np.array([3600.0, 5400.0, 7200.0, 1800.0])
    w = np.array([0.12, -0.05])
    f = dive_forecasts(range(1, 5), T, T[:, None] * w, [None] + [np.zeros(2)] * 3)
    rep = forecast_skill(f)
    assert max(rep.persistence_error_m) < 1e-9
    assert rep.driftnav_error_m == pytest.approx(tuple(np.linalg.norm(w) * T[1:]))


def test_inputs_are_checked():
    with pytest.raises(ValueError, match="durations_s must be positive"):
        dive_forecasts([1, 2], [100.0, 0.0], [[0, 0], [0, 0]], [None, None])
    with pytest.raises(ValueError, match="2 dives but 1 driftnav"):
        dive_forecasts([1, 2], [100.0, 10.0], [[0, 0], [0, 0]], [None])
