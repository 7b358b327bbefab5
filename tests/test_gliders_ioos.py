"""IOOS Glider DAC profiles, NetCDF 4 or 3: one current measurement per underwater segment, in m/s,
at the time the file's own CF units and calendar say."""

from __future__ import annotations

import datetime
import sys

import numpy as np
import pytest

pytest.importorskip("h5netcdf", reason="the NetCDF 4 test files are written with h5netcdf")

from agent.recording.gliders import NetCDF4Unreadable, detect_format, open_glider  # noqa: E402
from agent.recording.gliders.ioos import read_ioos  # noqa: E402
from sim.gliderlogs import simulate_mission, write_ioos_profiles  # noqa: E402

UTC = datetime.timezone.utc


@pytest.fixture(scope="module")
def mission():
    return simulate_mission(n_dives=5, seed=5)


def _segment_times(mission) -> np.ndarray:
    return np.array([0.5 * (d.gps_time_s[1] + d.gps_time_s[2]) for d in mission.dives])


@pytest.mark.parametrize("units", ["m s-1", "cm s-1"])
@pytest.mark.parametrize("netcdf3", [False, True])
def test_one_measurement_per_segment_in_si(tmp_path, mission, units, netcdf3):
    write_ioos_profiles(tmp_path, mission, profiles_per_dive=2, units=units, netcdf3=netcdf3)
    assert (tmp_path / next(iter(sorted(p.name for p in tmp_path.iterdir())))).read_bytes()[:3] == (
        b"CDF" if netcdf3 else b"\x89HD")
    assert detect_format(tmp_path) == "ioos"
    m = open_glider(tmp_path)
    assert m.format == "ioos" and m.dives == () and len(m.measurements) == len(mission.dives)
    meas = m.measurements
    assert np.all(np.diff(meas.time_s) > 0)
    assert np.allclose(meas.time_s, _segment_times(mission), rtol=0, atol=1e-6)
    for k, d in enumerate(mission.dives):
        assert np.allclose(meas.current_en_mps[k], d.drift_truth_en_m / d.duration_s, atol=1e-12)
    assert m.origin_latlon_deg == (meas.lat_deg[0], meas.lon_deg[0])
    assert np.allclose(meas.en_m[0], 0.0, atol=1e-6)
    assert np.allclose(m.frame.to_en_m(meas.lat_deg, meas.lon_deg), meas.en_m)


@pytest.mark.parametrize("netcdf3", [False, True])
@pytest.mark.parametrize("time_unit, epoch, epoch_text, calendar", [
    ("seconds", datetime.datetime(1990, 1, 1, tzinfo=UTC), None, None),        # the community converter's
    ("days", datetime.datetime(1950, 1, 1, tzinfo=UTC), "1950-01-01", "gregorian"),
    ("hours", datetime.datetime(2000, 1, 1, 6, tzinfo=UTC), "2000-1-1 06:00:00", "proleptic_gregorian"),
])
def test_times_follow_their_cf_units(tmp_path, mission, netcdf3, time_unit, epoch, epoch_text, calendar):
    write_ioos_profiles(tmp_path, mission, netcdf3=netcdf3, time_unit=time_unit, epoch=epoch,
                        epoch_text=epoch_text, calendar=calendar)
    m = open_glider(tmp_path)
    # days since 1950 in float64 hold ~1e-6 s at 2023: the decoded Unix time to 1 ms
    assert np.allclose(m.measurements.time_s, _segment_times(mission), rtol=0, atol=1e-3)


def test_a_model_calendar_is_refused(tmp_path, mission):
    write_ioos_profiles(tmp_path, mission, profiles_per_dive=1, calendar="360_day")
    with pytest.raises(ValueError, match=r"time_uv: calendar '360_day' has no real-world dates"):
        open_glider(tmp_path)


def test_a_time_that_is_not_cf_is_named(tmp_path, mission):
    import h5netcdf

    paths = write_ioos_profiles(tmp_path, mission, profiles_per_dive=1)
    with h5netcdf.File(paths[0], "a") as nc:
        nc.variables["time_uv"].attrs["units"] = "seconds"
    with pytest.raises(ValueError, match=r"time_uv: units 'seconds' are not a CF time"):
        open_glider(tmp_path)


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


def test_without_h5py_a_netcdf4_folder_says_what_to_install(tmp_path, mission, monkeypatch):
    write_ioos_profiles(tmp_path, mission, profiles_per_dive=1)
    monkeypatch.setitem(sys.modules, "h5py", None)          # as if the extra were not installed
    with pytest.raises(NetCDF4Unreadable, match=r"5 NetCDF 4 \(HDF5\) files \(IOOS Glider DAC profiles\).*"
                                                r"driftnav\[netcdf4\]"):
        open_glider(tmp_path)
    write_ioos_profiles(tmp_path / "nc3", mission, profiles_per_dive=1, netcdf3=True)
    assert len(open_glider(tmp_path / "nc3").measurements) == len(mission.dives)   # NetCDF 3 needs no extra
