"""IOOS Glider DAC profile NetCDF 4: one current measurement per underwater segment, in m/s."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("h5netcdf", reason="the 'ioos' extra (h5netcdf) is not installed")

from agent.recording.gliders import detect_format, open_glider  # noqa: E402
from agent.recording.gliders.ioos import read_ioos  # noqa: E402
from agent.recording.gliders.netcdf import EXTRA_HINT  # noqa: E402
from tests.support.glider_files import simulate_mission, write_ioos_profiles  # noqa: E402


@pytest.fixture(scope="module")
def mission():
    return simulate_mission(n_dives=5, seed=5)


@pytest.mark.parametrize("units", ["m s-1", "cm s-1"])
def test_one_measurement_per_segment_in_si(tmp_path, mission, units):
    write_ioos_profiles(tmp_path, mission, profiles_per_dive=2, units=units)
    assert detect_format(tmp_path) == "ioos"
    m = open_glider(tmp_path)
    assert m.format == "ioos" and m.dives == () and len(m.measurements) == len(mission.dives)
    meas = m.measurements
    assert np.all(np.diff(meas.time_s) > 0)
    for k, d in enumerate(mission.dives):
        assert meas.time_s[k] == pytest.approx(0.5 * (d.gps_time_s[1] + d.gps_time_s[2]))
        assert np.allclose(meas.current_en_mps[k], d.drift_truth_en_m / d.duration_s, atol=1e-12)
    assert np.abs(meas.current_en_mps).max() < 1.0
    assert m.origin_latlon_deg == (meas.lat_deg[0], meas.lon_deg[0])
    assert np.allclose(meas.en_m[0], 0.0, atol=1e-6)
    back = m.frame.to_en_m(meas.lat_deg, meas.lon_deg)
    assert np.allclose(back, meas.en_m)


def test_fill_values_are_dropped(tmp_path, mission):
    import h5netcdf

    paths = write_ioos_profiles(tmp_path, mission, profiles_per_dive=1)
    with h5netcdf.File(paths[1], "a") as nc:
        nc.variables["u"][...] = -999.0
    m = read_ioos(tmp_path)
    assert len(m.measurements) == len(mission.dives) - 1
    assert "1 fill rows dropped" in m.assumptions[0]


def test_units_are_checked(tmp_path, mission):
    import h5netcdf

    paths = write_ioos_profiles(tmp_path, mission, profiles_per_dive=1)
    with h5netcdf.File(paths[0], "a") as nc:
        nc.variables["v"].attrs["units"] = "1"
    with pytest.raises(ValueError, match="v: units '1'"):
        read_ioos(tmp_path)


def test_missing_extra_names_it(tmp_path, mission, monkeypatch):
    write_ioos_profiles(tmp_path, mission, profiles_per_dive=1)
    monkeypatch.setitem(sys.modules, "h5netcdf", None)
    assert detect_format(tmp_path) == "ioos"  # HDF5 magic alone, checked on opening
    with pytest.raises(ImportError, match=r"driftnav\[ioos\]"):
        open_glider(tmp_path)
    assert "ioos" in EXTRA_HINT
