"""Slocum logs: NMEA positions, grid-frame currents, the onboard current correction, real sample files."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from agent.recording.gliders import detect_format, open_glider
from agent.recording.gliders.slocum import (EXTRA_HINT, SlocumSeries, grid_convergence_deg, grid_to_true_en,
                                            infer_current_correction, nmea_to_deg, read_slocum, slocum_mission)
from sim.gliderlogs import simulate_mission
from tests.support.glider_files import slocum_series, to_nmea

FIX_STD_M = 5.0
DRIFT_TOL_M = 5.0 * FIX_STD_M * 2.0


@pytest.fixture(scope="module")
def mission():
    return simulate_mission(n_dives=6, seed=11, fix_std_m=FIX_STD_M, lat0=43.0, lon0=5.99)


def test_nmea_to_degrees():
    assert nmea_to_deg(4330.5) == pytest.approx(43.0 + 30.5 / 60.0, abs=1e-12)
    assert nmea_to_deg(-12545.0) == pytest.approx(-(125.0 + 45.0 / 60.0), abs=1e-12)
    assert nmea_to_deg(0.6) == pytest.approx(0.01, abs=1e-12)
    deg = np.array([-64.99, -0.5, 0.0, 43.999999, 179.9])
    assert np.allclose(nmea_to_deg(to_nmea(deg)), deg, atol=1e-12)


def _spherical_tm_xy(lat_deg, lon_deg, lon0_deg):
    """Spherical transverse Mercator (Snyder eqs. 8-1, 8-3) on the unit sphere, k0 = 1."""
    phi, dl = np.radians(lat_deg), np.radians(lon_deg - lon0_deg)
    b = np.cos(phi) * np.sin(dl)
    return 0.5 * np.log((1 + b) / (1 - b)), np.arctan2(np.tan(phi), np.cos(dl))


@pytest.mark.parametrize("lat,lon", [(43.0, 5.99), (-35.0, 151.2), (60.0, -2.9), (10.0, 20.9), (0.0, 4.0)])
def test_grid_convergence_against_the_projection(lat, lon):
    """Grid north's true azimuth from finite differences of the projection itself."""
    lon0 = (np.floor((lon + 180.0) / 6.0) + 1) * 6.0 - 183.0
    h = 1e-6
    x0, y0 = _spherical_tm_xy(lat, lon, lon0)
    xn, yn = _spherical_tm_xy(lat + h, lon, lon0)  # one step true north
    # True north seen in grid coordinates is rotated by -gamma from grid north.
    true_north_grid_azimuth = np.degrees(np.arctan2(xn - x0, yn - y0))
    assert grid_convergence_deg(lat, lon) == pytest.approx(-true_north_grid_azimuth, abs=1e-6)
    # A vector due grid north has true azimuth = convergence.
    e, n = grid_to_true_en([[0.0, 1.0]], grid_convergence_deg(lat, lon))[0]
    assert np.degrees(np.arctan2(e, n)) == pytest.approx(grid_convergence_deg(lat, lon), abs=1e-9)


@pytest.mark.parametrize("with_flag", [True, False])
def test_correction_on_is_removed_and_drifts_match_truth(mission, with_flag):
    series, used = slocum_series(mission, correction_on=True, with_flag=with_flag, first_estimate_en_mps=(0.05, 0.02))
    m = slocum_mission(SlocumSeries(series=series, vehicle="unit_000"), current_correction="auto")
    assert len(m.dives) == len(mission.dives)
    for got, sim, u in zip(m.dives, mission.dives, used):
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M
        assert np.allclose(got.onboard_forecast_en_mps, u, atol=1e-9)
    assert any("inferred on" in a for a in m.assumptions) != with_flag
    # Forcing "off" on a log flown with correction on leaves the current inside the track.
    off = slocum_mission(SlocumSeries(series=series), current_correction="off")
    errors = [np.linalg.norm(g.drift_en_m - s.drift_truth_en_m) for g, s in zip(off.dives, mission.dives)]
    assert max(errors) > 10 * DRIFT_TOL_M


def test_correction_off_is_inferred_and_left_alone(mission):
    series, used = slocum_series(mission, correction_on=False, with_flag=False, first_estimate_en_mps=(0.05, 0.02))
    m = slocum_mission(SlocumSeries(series=series), current_correction="auto")
    assert any("inferred off" in a for a in m.assumptions)
    for got, sim in zip(m.dives, mission.dives):
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M
    # The glider's new estimate after each dive is its drift rate, rotated back to true axes.
    for got, sim in zip(m.dives, mission.dives):
        assert np.linalg.norm(got.onboard_dac_en_mps - sim.drift_truth_en_m / sim.duration_s) < DRIFT_TOL_M / sim.duration_s


def test_inference_needs_a_prior_estimate():
    assert infer_current_correction([np.array([100.0, 0.0])], [1000.0], [np.zeros(2)], [np.array([0.1, 0.0])]) is None
    u = np.array([0.1, 0.0])
    on = infer_current_correction([np.array([50.0, 0.0])], [1000.0], [u], [u + 0.05])
    off = infer_current_correction([np.array([50.0, 0.0])], [1000.0], [u], [np.array([0.05, 0.0])])
    assert on is True and off is False


def test_bad_mode_is_refused(mission):
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    with pytest.raises(ValueError, match="current_correction 'maybe'"):
        slocum_mission(SlocumSeries(series=series), current_correction="maybe")


def test_missing_extra_names_it(tmp_path, monkeypatch):
    f = tmp_path / "x.sbd"
    f.write_bytes(b"dbd_label:    DBD(dinkum_binary_data)file\n")
    monkeypatch.setitem(sys.modules, "dbdreader", None)
    with pytest.raises(ImportError) as info:
        read_slocum(f)
    assert str(info.value) == EXTRA_HINT and "slocum" in str(info.value)


dbdreader = pytest.importorskip("dbdreader", reason="the 'slocum' extra (dbdreader) is not installed")
SAMPLE = os.path.join(os.path.dirname(dbdreader.__file__), "data", "ammonite-2008-028-01-000.mbd")


def test_real_sample_file(tmp_path):
    """dbdreader's own sample .mbd (one 1.6 h dive): our drift rate agrees with the glider's own estimate."""
    assert detect_format(SAMPLE) == "slocum"
    m = open_glider(SAMPLE, cache_dir=tmp_path)
    assert m.format == "slocum" and m.vehicle == "ammonite" and len(m.dives) == 1
    d = m.dives[0]
    # Fix positions: our NMEA conversion against dbdreader's own.
    db = dbdreader.DBD(SAMPLE, cacheDir=str(tmp_path))
    t, lat = db.get("m_gps_lat", decimalLatLon=True, discardBadLatLon=True)
    _, lon = db.get("m_gps_lon", decimalLatLon=True, discardBadLatLon=True)
    db.close()
    assert m.origin_latlon_deg == pytest.approx((lat[0], lon[0]), abs=1e-12)
    assert d.fix_latlon_deg == pytest.approx((lat[t == d.cycle.time_s[-1]][0], lon[t == d.cycle.time_s[-1]][0]), abs=1e-12)
    rate = d.drift_en_m / d.duration_s
    assert 0.01 < np.linalg.norm(rate) < 1.0
    assert np.linalg.norm(rate - d.onboard_dac_en_mps) < 0.01
    assert np.allclose(d.onboard_forecast_en_mps, 0.0)


def test_unopenable_file_points_at_the_cache_dir(tmp_path):
    factored = os.path.join(os.path.dirname(dbdreader.__file__), "data", "amadeus-2014-204-05-000.sbd")
    with pytest.raises(ValueError, match="--cache-dir"):
        open_glider(factored, cache_dir=tmp_path)


def test_a_yo_near_the_surface_without_a_fix_stays_one_dive(mission):
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    t, depth = series["m_depth"]
    d = mission.dives[2]
    mid = d.sample_time_s[d.sample_time_s.size // 2]
    series["m_depth"] = (np.append(t, mid + 0.5), np.append(depth, 1.0))  # a shallow inflection, no fix
    m = slocum_mission(SlocumSeries(series=series))
    assert len(m.dives) == len(mission.dives)
    assert np.linalg.norm(m.dives[2].drift_en_m - d.drift_truth_en_m) < DRIFT_TOL_M


def test_detection_from_content_on_the_wheels_samples(tmp_path):
    data = os.path.join(os.path.dirname(dbdreader.__file__), "data")
    # Plain and lz4-compressed binary logs, whatever their names say.
    for name in ("ammonite-2008-028-01-000.mbd", "amadeus-2014-203-00-000.SBD", "01600000.dcd", "02450133.tcd"):
        target = tmp_path / f"renamed-{name}.bin"
        target.write_bytes(open(os.path.join(data, name), "rb").read())
        assert detect_format(target) == "slocum", name
    for name in ("01600000.mlg", "dbd2asc_output.txt", "empty-2014-204-05-000.dbd"):
        assert detect_format(os.path.join(data, name)) is None, name


def test_one_utm_zone_for_the_whole_mission(mission):
    """The fixture's route crosses 6 deg E, a UTM zone edge, where per-position convergence flips sign."""
    lons = [mission.frame.to_latlon(d.gps_meas_en_m)[1] for d in mission.dives]
    assert min(map(min, lons)) < 6.0 < max(map(max, lons))
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    default = slocum_mission(SlocumSeries(series=series))
    t0 = series["m_depth"][0][0]
    same = slocum_mission(SlocumSeries(series=dict(series, x_lmc_utm_zone_digit=(np.array([t0]), np.array([31.0])))))
    other = slocum_mission(SlocumSeries(series=dict(series, x_lmc_utm_zone_digit=(np.array([t0]), np.array([32.0])))))
    for a, b, c, sim in zip(default.dives, same.dives, other.dives, mission.dives):
        assert np.array_equal(a.onboard_dac_en_mps, b.onboard_dac_en_mps)
        truth = sim.drift_truth_en_m / sim.duration_s
        assert np.linalg.norm(a.onboard_dac_en_mps - truth) < DRIFT_TOL_M / sim.duration_s
        # Zone 32's central meridian (9 deg E) is 6 deg further: about 4 deg more rotation at 43 N.
        (ce, cn), (ae, an) = c.onboard_dac_en_mps, a.onboard_dac_en_mps
        turn = np.degrees(np.arctan2(ce * an - cn * ae, ce * ae + cn * an))
        assert abs(turn) == pytest.approx(4.1, abs=0.2)


def test_sparse_realtime_track_is_carried_to_the_surfacing(mission):
    """.sbd-like logs: a dead-reckoned sample every 30 min, none in the dive's last 20 minutes."""
    series, _ = slocum_series(mission, correction_on=False, with_flag=False)
    t, lat = series["m_lat"]
    _, lon = series["m_lon"]
    keep = np.zeros(t.size, bool)
    for d in mission.dives:
        surface = np.isin(t, d.gps_time_s)
        under = np.flatnonzero(np.isin(t, d.sample_time_s))
        sparse = under[::90]
        sparse = sparse[t[sparse] < d.sample_time_s[-1] - 1200.0]
        keep |= surface
        keep[sparse] = True
    series = dict(series, m_lat=(t[keep], lat[keep]), m_lon=(t[keep], lon[keep]))
    m = slocum_mission(SlocumSeries(series=series))
    assert any("extended to the surfacing" in a for a in m.assumptions)
    for got, sim in zip(m.dives, mission.dives):
        # 20 minutes at a mean velocity whose speed varies +-10 % and heading +-3 deg over the dive.
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M + 0.1 * 0.25 * 1200.0
