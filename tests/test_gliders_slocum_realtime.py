"""Slocum real-time logs as they come: sparse state variables, fixes logged late, surface stays
without a logged fix, invalid fixes; then the real usf-bass set (tests/data/usf-bass-2016)."""

from __future__ import annotations

import datetime
from pathlib import Path

import numpy as np
import pytest

from agent.recording.gliders import open_glider
from agent.recording.gliders.slocum import SlocumSeries, segment_name, slocum_mission
from sim.gliderlogs import simulate_mission
from tests.support.glider_files import slocum_series, to_nmea

FIX_STD_M = 5.0
DRIFT_TOL_M = 5.0 * FIX_STD_M * 2.0


@pytest.fixture(scope="module")
def mission():
    return simulate_mission(n_dives=6, seed=11, fix_std_m=FIX_STD_M, lat0=43.0, lon0=5.99)


def _with(series: dict, name: str, t, v) -> dict:
    """`series` with samples (t, v) added to parameter `name`, in time order."""
    old_t, old_v = series.get(name, (np.empty(0), np.empty(0)))
    t, v = np.concatenate([old_t, np.atleast_1d(t)]), np.concatenate([old_v, np.atleast_1d(v)])
    order = np.argsort(t, kind="stable")
    return dict(series, **{name: (t[order], v[order])})


def _without(series: dict, name: str, t) -> dict:
    keep = ~np.isin(series[name][0], np.atleast_1d(t))
    return dict(series, **{name: (series[name][0][keep], series[name][1][keep])})


def _nmea(mission, en_m):
    lat, lon = mission.frame.to_latlon(en_m)
    return float(to_nmea(lat)[0]), float(to_nmea(lon)[0])


def _descent_s(series, after_s: float) -> float:
    t, depth = series["m_depth"]
    return float(t[(t > after_s) & (depth > 2.0)][0])


def test_a_handful_of_state_samples_does_not_decide_the_dives(mission):
    """x_dr_state logged 3 times in the whole log (all 'awaiting dive'): m_depth decides."""
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    t0 = series["m_depth"][0][0]
    series["x_dr_state"] = (t0 + np.array([0.0, 1.0, 2.0]), np.array([4.0, 4.0, 4.0]))
    m = slocum_mission(SlocumSeries(series=series))
    assert len(m.dives) == len(mission.dives)
    assert "m_depth > 2 m" in m.assumptions[0]
    for got, sim in zip(m.dives, mission.dives):
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M


def test_fixes_logged_underwater_neither_start_nor_end_a_dive(mission):
    """Each dive also logs a fix 30 s into its descent (an older fix, 50 m off): the dive still
    starts at the last surface fix, and every dive keeps its own surfacing fix."""
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    for d in mission.dives:
        t_late = _descent_s(series, d.gps_time_s[1]) + 30.0
        lat, lon = _nmea(mission, d.gps_meas_en_m[1] + [50.0, 0.0])
        series = _with(_with(series, "m_gps_lat", t_late, lat), "m_gps_lon", t_late, lon)
    m = slocum_mission(SlocumSeries(series=series))
    assert len(m.dives) == len(mission.dives)
    assert any(f"{len(mission.dives)} GPS fixes stamped underwater" in a for a in m.assumptions)
    for got, sim in zip(m.dives, mission.dives):
        assert got.cycle.time_s[0] == sim.gps_time_s[1] and got.cycle.time_s[-1] == sim.gps_time_s[2]
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M
    ends = [d.cycle.surface_time_s for d in m.dives]
    assert len(set(ends)) == len(ends)
    assert all(b.cycle.dive_time_s >= a.cycle.surface_time_s for a, b in zip(m.dives, m.dives[1:]))


def test_an_invalid_fix_does_not_end_a_dive(mission):
    """m_gps_status 1 on a fix 10 s before dive 3's real surfacing fix, 400 m off."""
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    d = mission.dives[2]
    t_bad = d.gps_time_s[2] - 10.0
    lat, lon = _nmea(mission, d.gps_meas_en_m[2] + [400.0, 0.0])
    series = _with(_with(series, "m_gps_lat", t_bad, lat), "m_gps_lon", t_bad, lon)
    series = _with(_with(series, "m_depth", t_bad, 0.3), "m_gps_status", [t_bad, d.gps_time_s[2]], [1.0, 0.0])
    m = slocum_mission(SlocumSeries(series=series))
    assert m.dives[2].cycle.surface_time_s == d.gps_time_s[2]
    assert np.linalg.norm(m.dives[2].drift_en_m - d.drift_truth_en_m) < DRIFT_TOL_M


def test_a_long_surface_stay_is_not_part_of_the_dive(mission):
    """Dive 3's last logged fix is 10 min before its descent (GPS2 not logged). Without anything
    newer its drift would hold the surface drift: skipped. When the glider's own m_lat/lon jump
    to a newer fix at the surface (as Slocums reset their position at each fix), it starts there."""
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    d = mission.dives[2]
    t2 = d.gps_time_s[1]
    unlogged = _without(_without(series, "m_gps_lat", t2), "m_gps_lon", t2)
    skipped = slocum_mission(SlocumSeries(series=_without(_without(unlogged, "m_lat", t2), "m_lon", t2)))
    assert len(skipped.dives) == len(mission.dives) - 1
    assert any("more than 10 min at the surface" in a for a in skipped.assumptions)
    # The glider holds its older fix at the surface, then jumps to the unlogged GPS2 fix.
    lat, lon = _nmea(mission, d.gps_meas_en_m[0])
    held = _with(_with(unlogged, "m_lat", t2 - 60.0, lat), "m_lon", t2 - 60.0, lon)
    m = slocum_mission(SlocumSeries(series=held))
    assert len(m.dives) == len(mission.dives)
    got = m.dives[2]
    assert got.cycle.time_s[0] == t2 and got.cycle.start_std_m > FIX_STD_M
    assert np.linalg.norm(got.drift_en_m - d.drift_truth_en_m) < DRIFT_TOL_M
    assert any("own surface position" in n for n in got.notes)


def test_a_log_without_a_dive_is_an_error_saying_what_it_holds(mission):
    series, _ = slocum_series(mission, correction_on=False, with_flag=True)
    t, depth = series["m_depth"]
    series["m_depth"] = (t, np.minimum(depth, 1.0))          # never below 2 m
    with pytest.raises(ValueError, match=r"unit_1: no dive found in 3 files: 18 surface GPS fixes .*"
                                         r"m_depth samples \(0 underwater"):
        slocum_mission(SlocumSeries(series=series, vehicle="unit_1", files=3))


@pytest.mark.parametrize("name, expected", [
    ("usf-bass-2016-252-1-3", ("usf-bass", "2016-252-1-3")), ("usf-sam-2016-252-1-3", ("usf-sam", "2016-252-1-3")),
    ("ammonite-2008-028-01-000", ("ammonite", "2008-028-01-000")), ("unit_123", ("unit_123", "unit_123"))])
def test_the_vehicle_keeps_its_whole_name(name, expected):
    assert segment_name(name) == expected


dbdreader = pytest.importorskip("dbdreader", reason="the 'slocum' extra (dbdreader) is not installed")
USF_BASS = Path(__file__).parent / "data" / "usf-bass-2016"
UTC = datetime.timezone.utc


def _unix(text: str) -> float:
    return datetime.datetime.strptime(text, "%Y-%m-%d %H:%M:%S").replace(tzinfo=UTC).timestamp()


@pytest.fixture(scope="module")
def usf_bass():
    return open_glider(USF_BASS / "binary", cache_dir=USF_BASS / "cac")


@pytest.fixture(scope="module")
def usf_bass_depth(tmp_path_factory):
    """m_depth of the real log, read with dbdreader directly (not through the reader)."""
    files = sorted(str(f) for f in (USF_BASS / "binary").glob("*.sbd"))
    multi = dbdreader.MultiDBD(filenames=files, cacheDir=str(USF_BASS / "cac"))
    t, depth = multi.get("m_depth")
    multi.close()
    return t, depth


def test_the_real_usf_bass_dives(usf_bass, usf_bass_depth):
    """17 surfacings with a fix after a dive (PROVENANCE.md); fixes stamped at 3-26 m start or end none."""
    m = usf_bass
    assert m.format == "slocum" and m.vehicle == "usf-bass"
    assert len(m.dives) == 17
    names = [d.dive for d in m.dives]
    assert len(set(names)) == 17 and names[0] == "2016-252-1-0" and names[-1].startswith("2016-253-0-")
    starts = np.array([d.cycle.dive_time_s for d in m.dives])
    ends = np.array([d.cycle.surface_time_s for d in m.dives])
    assert len(set(ends)) == 17 and np.all(starts < ends) and np.all(starts[1:] >= ends[:-1])
    t, depth = usf_bass_depth
    assert np.all(np.interp(starts, t, depth) < 2.0) and np.all(np.interp(ends, t, depth) < 2.0)
    for late in ("2016-09-09 14:37:22", "2016-09-10 09:31:24", "2016-09-10 03:12:53"):
        assert _unix(late) not in set(starts) | set(ends)
    for d in m.dives:
        assert np.linalg.norm(d.drift_en_m) / d.duration_s < 0.5       # a shelf current, 0.03-0.16 m/s
    assert m.frame.lat0_deg == pytest.approx(28.35, abs=0.01) and m.frame.lon0_deg == pytest.approx(-80.28, abs=0.01)


def test_the_real_35_minute_surface_stay(usf_bass):
    """The glider surfaced at 02:29, its log keeps fixes of 02:30 and 02:31 only, it dived at 03:06
    after resetting its own position to a newer fix at 03:06:33: the dive starts there."""
    dive = next(d for d in usf_bass.dives if d.cycle.dive_time_s > _unix("2016-09-10 02:31:26"))
    assert dive.cycle.dive_time_s == pytest.approx(_unix("2016-09-10 03:06:33"), abs=1.0)   # sub-second stamps
    assert dive.cycle.dive_time_s - _unix("2016-09-10 02:31:25") > 30 * 60
    assert any("own surface position" in n for n in dive.notes)
