"""Seaglider basestation NetCDF: every dive a cycle, drifts equal to the simulated truth to the fix noise."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agent.core.geo import LocalFrame, meridional_radius_m
from agent.recording.gliders import detect_format, open_glider
from sim.gliderlogs import SimDive, SimMission, simulate_mission, write_seaglider_dive, write_seaglider_mission

FIX_STD_M = 5.0
# Drift error = fix noise at both ends: per component sigma*sqrt(2); 5 sigma bound on the norm.
DRIFT_TOL_M = 5.0 * FIX_STD_M * np.sqrt(2.0) * np.sqrt(2.0)


@pytest.fixture(scope="module")
def mission():
    return simulate_mission(n_dives=6, seed=3, fix_std_m=FIX_STD_M)


def test_every_dive_is_a_cycle_with_the_true_drift(tmp_path, mission):
    write_seaglider_mission(tmp_path, mission)
    assert detect_format(tmp_path) == "seaglider"
    m = open_glider(tmp_path)
    assert m.format == "seaglider" and m.vehicle == "SG543"
    assert [d.dive for d in m.dives] == [d.number for d in mission.dives]
    for got, sim in zip(m.dives, mission.dives):
        assert got.cycle.time_s[0] == sim.gps_time_s[1] and got.cycle.time_s[-1] == sim.gps_time_s[2]
        assert np.all(np.diff(got.cycle.time_s) > 0)
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M
        # DR restarts at GPS2: the first fix of the mission (GPS1 of dive 1) is the origin.
        gps2 = m.frame.to_en_m(*mission.frame.to_latlon(sim.gps_meas_en_m[1]))[0]
        assert np.linalg.norm(got.cycle.dr_en_m[0] - gps2) < 1e-6
        assert got.cycle.fix_std_m == FIX_STD_M


def test_basestation3_netcdf4_files_read_the_same(tmp_path, mission):
    pytest.importorskip("h5netcdf", reason="the NetCDF 4 test files are written with h5netcdf")
    write_seaglider_mission(tmp_path / "nc3", mission)
    write_seaglider_mission(tmp_path / "nc4", mission, netcdf4=True)
    assert (tmp_path / "nc4" / "p5430001.nc").read_bytes()[:4] == b"\x89HDF"
    assert detect_format(tmp_path / "nc4") == "seaglider"
    a, b = open_glider(tmp_path / "nc3"), open_glider(tmp_path / "nc4")
    assert b.vehicle == "SG543" and len(b.dives) == len(a.dives)
    for x, y in zip(a.dives, b.dives):
        assert np.array_equal(x.cycle.dr_en_m, y.cycle.dr_en_m) and np.array_equal(x.cycle.fix_en_m, y.cycle.fix_en_m)
        assert np.array_equal(x.onboard_dac_en_mps, y.onboard_dac_en_mps)


def test_origin_is_the_first_fix_and_latlon_round_trips(tmp_path, mission):
    write_seaglider_mission(tmp_path, mission)
    m = open_glider(tmp_path)
    lat0, lon0 = mission.frame.to_latlon(mission.dives[0].gps_meas_en_m[0])
    assert m.origin_latlon_deg == pytest.approx((lat0[0], lon0[0]), abs=1e-9)
    d = m.dives[2]
    back = m.frame.to_en_m(*d.fix_latlon_deg)
    assert np.allclose(back[0], d.cycle.fix_en_m, atol=1e-6)
    assert d.track_latlon_deg.shape == (d.cycle.dr_en_m.shape[0], 2)


def test_onboard_estimates_units_and_order(tmp_path, mission):
    write_seaglider_mission(tmp_path, mission)
    m = open_glider(tmp_path)
    for k, (got, sim) in enumerate(zip(m.dives, mission.dives)):
        truth = sim.drift_truth_en_m / sim.duration_s
        assert np.linalg.norm(got.onboard_dac_en_mps - truth) < DRIFT_TOL_M / sim.duration_s
        # surface_curr_* are cm/s in the file: read as m/s they would be 100x too large.
        surf_truth = (sim.gps_meas_en_m[1] - sim.gps_meas_en_m[0]) / (sim.gps_time_s[1] - sim.gps_time_s[0])
        assert np.allclose(got.surface_current_en_mps, surf_truth, atol=1e-9)
        assert np.linalg.norm(got.surface_current_en_mps) < 1.0
        if k == 0:
            assert got.onboard_forecast_en_mps is None
        else:
            assert np.array_equal(got.onboard_forecast_en_mps, m.dives[k - 1].onboard_dac_en_mps)


@pytest.mark.parametrize("units", ["cm/s", "m/s"])
def test_speed_heading_track_honours_the_units_attribute(tmp_path, mission, units):
    """Without displacement variables the track is horz_speed x true heading (eng_head + magvar).

    The file states horz_speed in cm/s (the basestation's unit) or m/s; both must give the
    true drift, so a reader that ignored the attribute fails one of the two cases by 100x.
    """
    for d in mission.dives:
        write_seaglider_dive(tmp_path / f"d{d.number}.nc", mission, d, displacement=False, horz_speed_units=units)
    m = open_glider(tmp_path, format="seaglider")
    assert len(m.dives) == len(mission.dives)
    assert any("horz_speed" in a for a in m.assumptions)
    for got, sim in zip(m.dives, mission.dives):
        # Per-sample speed x interval reproduces the simulated steps exactly: only fix noise remains.
        assert np.linalg.norm(got.drift_en_m - sim.drift_truth_en_m) < DRIFT_TOL_M


def test_unknown_units_are_refused(tmp_path, mission):
    from scipy.io import netcdf_file

    path = write_seaglider_dive(tmp_path / "p5430001.nc", mission, mission.dives[0], displacement=False)
    with netcdf_file(path, "a", mmap=False) as nc:
        nc.variables["horz_speed"].units = "furlongs/fortnight"
    with pytest.raises(ValueError, match="horz_speed.*furlongs"):
        open_glider(path)


def test_missing_fix_skips_the_dive_and_says_so(tmp_path, mission):
    from scipy.io import netcdf_file

    paths = write_seaglider_mission(tmp_path, mission)
    with netcdf_file(paths[0], "a", mmap=False) as nc:  # the last dive (written first)
        lat = nc.variables["log_gps_lat"]
        lat[2] = np.nan
    m = open_glider(tmp_path)
    assert len(m.dives) == len(mission.dives) - 1
    assert any("skipped" in a for a in m.assumptions)


@pytest.mark.parametrize("netcdf4", [False, True])
def test_basestation_qc_flags(tmp_path, mission, netcdf4):
    if netcdf4:
        pytest.importorskip("h5netcdf", reason="the NetCDF 4 test files are written with h5netcdf")
    a, b, c = mission.dives[:3]
    write_seaglider_dive(tmp_path / "a.nc", mission, a, netcdf4=netcdf4, qc={"GPS2_qc": "1", "GPSE_qc": "1"})
    write_seaglider_dive(tmp_path / "b.nc", mission, b, netcdf4=netcdf4, qc={"GPSE_qc": "4"})
    # The flight model failed on dive c: its glide-slope steps (here 5 % long) are used instead.
    write_seaglider_dive(tmp_path / "c.nc", mission, c, netcdf4=netcdf4, qc={"hdm_qc": "4"}, gsm_scale=1.05)
    m = open_glider(tmp_path)
    assert [d.dive for d in m.dives] == [a.number, c.number]
    assert any("GPSE_qc bad" in n for n in m.assumptions)
    assert "glide-slope" in m.dives[1].notes[0]
    expected = c.drift_truth_en_m - 0.05 * c.step_en_m.sum(axis=0)
    assert np.linalg.norm(m.dives[1].drift_en_m - expected) < DRIFT_TOL_M
    assert np.linalg.norm(m.dives[0].drift_en_m - a.drift_truth_en_m) < DRIFT_TOL_M


def test_not_a_seaglider_file(tmp_path):
    p = tmp_path / "x.nc"
    p.write_bytes(b"CDF\x01" + b"\0" * 60)
    assert detect_format(p) is None
    with pytest.raises(ValueError, match="not a recognised glider log"):
        open_glider(p)


def _far_dive(frame, start_en_m, through_water_m, drift_m, t0_s: float, n=360, dive_s=3 * 3600.0) -> SimDive:
    """One dive starting at `start_en_m` of the mission frame, flying `through_water_m` and drifting
    `drift_m`, both east/north *at the start* (its own tangent plane), as the basestation's flight
    model measures them; its fixes are taken to the mission frame geodetically."""
    start = LocalFrame(*(float(x[0]) for x in frame.to_latlon(start_en_m)))
    local = np.array([[0.0, 0.0], [0.0, 0.0], np.add(through_water_m, drift_m)])
    gps_en = frame.to_en_m(*start.to_latlon(local))
    t_gps = t0_s + np.array([0.0, 600.0, 600.0 + dive_s])
    times = t_gps[1] + dive_s * np.arange(1, n + 1) / (n + 1)
    steps = np.tile(np.asarray(through_water_m, float) / n, (n, 1))
    return SimDive(number=7, gps_time_s=t_gps, gps_true_en_m=gps_en, gps_meas_en_m=gps_en, sample_time_s=times,
                   true_en_m=np.zeros((n, 2)), heading_true_deg=np.zeros(n), speed_mps=np.full(n, 0.3),
                   step_en_m=steps, depth_m=np.full(n, 100.0), drift_truth_en_m=np.asarray(drift_m, float))


def test_a_dive_far_from_the_origin_is_flown_in_its_own_frame(tmp_path):
    """60 km east of the first fix at 60 N the mission frame's north is turned by ~0.9 deg from
    the local north: a 3 km northward through-water track must still run along the meridian."""
    frame = LocalFrame(60.0, -8.0)
    first = simulate_mission(n_dives=1, seed=1, lat0=60.0, lon0=-8.0, fix_std_m=0.0)  # the origin's dive
    dive = _far_dive(frame, [60e3, 0.0], through_water_m=(0.0, 3000.0), drift_m=(200.0, 100.0),
                     t0_s=first.dives[0].gps_time_s[2] + 3600.0)
    mission = SimMission(frame=frame, dives=[first.dives[0], dive], fix_std_m=5.0)
    write_seaglider_mission(tmp_path, mission)
    m = open_glider(tmp_path)
    got = m.dives[-1]
    lat2, lon2 = got.start_latlon_deg
    end_lat, end_lon = got.track_latlon_deg[-1]
    # Due north stays on the meridian; the latitude grows by the meridian arc (3000 m / M).
    assert end_lon == pytest.approx(lon2, abs=1e-9)
    assert end_lat == pytest.approx(lat2 + np.degrees(3000.0 / meridional_radius_m(lat2)), abs=1e-7)
    # The drift keeps its length and its angle to the track (the frames differ by a rotation only).
    drift, track = got.drift_en_m, got.cycle.dr_en_m[-1] - got.cycle.dr_en_m[0]
    assert np.linalg.norm(drift) == pytest.approx(np.hypot(200.0, 100.0), abs=0.05)
    turn = np.degrees(np.arctan2(drift[0], drift[1]) - np.arctan2(track[0], track[1]))
    assert turn == pytest.approx(np.degrees(np.arctan2(200.0, 100.0)), abs=0.01)


def test_only_the_needed_variables_are_read_and_the_result_is_the_same(tmp_path, mission, monkeypatch):
    """A basestation 3 file holds ~570 variables: padding does not change the dives, and the
    reader reads only what it needs."""
    pytest.importorskip("h5netcdf", reason="NetCDF 4 test files are written with h5netcdf")
    from agent.recording.gliders import netcdf

    two = dataclasses.replace(mission, dives=mission.dives[:2])       # 570 variables are slow to write
    write_seaglider_mission(tmp_path / "plain", two, netcdf4=True)
    write_seaglider_mission(tmp_path / "full", two, netcdf4=True, variables_total=570)
    read = []
    original = netcdf.NetCDFFile.read
    monkeypatch.setattr(netcdf.NetCDFFile, "read", lambda self, name: read.append(name) or original(self, name))
    a, b = open_glider(tmp_path / "plain"), open_glider(tmp_path / "full")
    for x, y in zip(a.dives, b.dives):
        assert np.array_equal(x.cycle.dr_en_m, y.cycle.dr_en_m) and np.array_equal(x.cycle.fix_en_m, y.cycle.fix_en_m)
    assert not [n for n in read if "pad" in n.lower() or "TEXT" in n]
    assert len(set(read)) <= 20


def test_no_usable_dive_is_an_error_naming_why(tmp_path, mission):
    for d in mission.dives[:2]:
        write_seaglider_dive(tmp_path / f"p543{d.number:04d}.nc", mission, d, qc={"GPSE_qc": "4"})
    with pytest.raises(ValueError, match=r"no dive found in 2 Seaglider files: .*GPSE_qc bad"):
        open_glider(tmp_path)


REAL = Path(__file__).parent / "data" / "sg005-demo"


def test_the_real_sg005_mission():
    """SG005, Iceland-Faroe Ridge 2008 (tests/data/sg005-demo, PROVENANCE.md): five dives, the
    first a 52 m test dive whose flight model failed (hdm_qc 4: glide-slope displacements)."""
    m = open_glider(REAL)
    assert m.format == "seaglider" and m.vehicle == "SG005"
    assert [d.dive for d in m.dives] == [1, 2, 3, 4, 5]
    assert "glide-slope" in m.dives[0].notes[0] and all("hydrodynamic" in d.notes[0] for d in m.dives[1:])
    fixes = [d.cycle.surface_time_s for d in m.dives]
    assert len(set(fixes)) == 5 and np.all(np.diff(fixes) > 0)
    for prev, d in zip(m.dives, m.dives[1:]):
        assert d.cycle.dive_time_s >= prev.cycle.surface_time_s       # one dive after the other
    for d in m.dives:
        rate = np.linalg.norm(d.drift_en_m) / d.duration_s
        assert rate < 0.7, (d.dive, rate)                               # PROVENANCE: 0.2-0.5 m/s
        if d.onboard_dac_en_mps is not None:     # our drift rate against the basestation's own DAC
            assert np.linalg.norm(d.drift_en_m / d.duration_s - d.onboard_dac_en_mps) < 0.05
    assert m.dives[0].onboard_dac_en_mps is None                        # the test dive has no DAC
