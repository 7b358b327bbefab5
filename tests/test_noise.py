"""The drift noise's features: what a dive's drift error grows with, read off its track."""

import numpy as np
import pytest

from agent.estimation.em import segment_track
from agent.estimation.noise import DriftNoise, dive_features, still_ends


def track(still_head_s=120.0, still_tail_s=300.0, dive_s=3600.0, speed_mps=0.25, dt_s=10.0):
    """A dead-reckoned track: at rest at the surface, a straight dive east, at rest again."""
    t = np.arange(0.0, still_head_s + dive_s + still_tail_s + dt_s / 2, dt_s)
    moving = np.clip(t - still_head_s, 0.0, dive_s)
    return t, np.column_stack([speed_mps * moving, np.zeros_like(t)])


def test_still_ends_are_where_dead_reckoning_does_not_move():
    t, dr = track()
    h, k = still_ends(t, dr)
    assert t[h] == pytest.approx(120.0) and t[k] == pytest.approx(120.0 + 3600.0)
    h, k = still_ends(*track(0.0, 0.0))
    assert (h, k) == (0, len(track(0.0, 0.0)[0]) - 1)
    t = np.array([0.0, 10.0, 20.0])
    assert still_ends(t, np.zeros((3, 2))) == (2, 0)      # never moved: all at the surface


def test_dive_features_are_duration_distance_surface_time_and_forecast_std():
    t, dr = track()
    seg = segment_track(t, dr, 40)
    duration, distance, surface, std = dive_features(t, dr, seg.path_length_m, 55.0)
    assert duration == pytest.approx(4020.0)
    assert distance == pytest.approx(0.25 * 3600.0, rel=1e-9)   # straight: the path is the displacement
    assert surface == pytest.approx(420.0)
    assert std == 55.0


def test_the_noise_variance_is_the_sum_of_its_terms():
    noise = DriftNoise(rate_mps=2e-3, rel=0.05, unknown=0.1, distance_rel=0.01, surface_mps=0.05)
    f = np.array([4000.0, 900.0, 420.0, 55.0])
    want = 50.0 + (2e-3 * 4000) ** 2 + (0.05 * 300) ** 2 + (0.01 * 900) ** 2 + (0.05 * 420) ** 2 + (0.1 * 55) ** 2
    assert noise.var_m2(50.0, f, 300.0) == pytest.approx(want)
    # the log-gradient of each term by finite differences
    for j, name in enumerate(noise.learnable_names):
        h = 1e-6
        up = noise.with_theta(noise.theta + h * np.eye(noise.n_params)[j]).var_m2(50.0, f, 300.0)
        down = noise.with_theta(noise.theta - h * np.eye(noise.n_params)[j]).var_m2(50.0, f, 300.0)
        assert noise.var_m2_log_grads(f[None], np.array([300.0]))[j][0] == pytest.approx((up - down) / (2 * h), rel=1e-6), name
