"""`reprocess`: real and simulated missions on Dask into one Dataset, read back from Zarr and NetCDF.

Truth: each mission's own replay (`agent.shell.replay.replay`, its cycles and forecast skill
report), the simulator's ground truth (the glider simulator's fixes, times and true drifts; the
MAVLink simulator's truth document), and the IOOS compliance checker for CF-1.8 and ACDD-1.3.
The inputs are the two real missions of tests/data (Seaglider SG005, Slocum usf-bass), two
simulated Seaglider missions, one with a fix 60 km off (the estimator refuses that dive), a
simulated ROV recording (MCAP) and a Seaglider mission whose every fix the basestation flagged
bad, which must fail alone.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from compliance_checker.runner import CheckSuite
from dask.distributed import LocalCluster

from agent.core.config import AgentConfig
from agent.recording.archive import QC_FAIL, QC_NOT_EVALUATED, QC_PASS, QC_SUSPECT, qc_flags
from agent.estimation.estimator import CurrentEstimator
from agent.estimation.ensemble import make_estimator
from agent.shell.missions import find_missions
from agent.shell.reprocess import method_text
from agent.shell.replay import replay
from sim.gliderlogs import default_current_en_mps, simulate_mission, write_seaglider_mission
from tests.support.cli import run_cli
from tests.support.harness import THINNED, recorded_run, sim_config

pytestmark = pytest.mark.slow        # a Dask cluster of worker processes, the CLI as a process

DATA = Path(__file__).parent / "data"
REAL = {"sg005-demo": (DATA / "sg005-demo", None),
        "usf-bass-2016": (DATA / "usf-bass-2016" / "binary", DATA / "usf-bass-2016" / "cac")}
SIMULATED = {"sim-a": dict(seed=11, lat0=47.6, start_unix_s=1.70e9),
             "sim-b": dict(seed=12, lat0=-33.9, lon0=151.3, start_unix_s=1.71e9)}
PUBLISHER = {"id": "driftnav-test-archive", "naming_authority": "org.example", "creator_name": "A. Pilot",
             "creator_email": "pilot@example.org", "creator_url": "https://example.org", "institution": "Example",
             "project": "test", "publisher_name": "Example", "publisher_email": "data@example.org",
             "publisher_url": "https://example.org", "acknowledgement": "none"}
# No CF standard name exists for a realised forecast error or an ensemble weight.
NO_CF_NAME = {"forecast_error", "persistence_error", "weight_persistence", "weight_static", "weight_spacetime",
              "weight_tidal", "weight_tidal_persistence"}


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    root = tmp_path_factory.mktemp("reprocess")
    folder = root / "missions"
    sims = {}
    for name, kw in SIMULATED.items():
        sims[name] = simulate_mission(n_dives=4, **kw)
        write_seaglider_mission(folder / name, sims[name])
    write_seaglider_mission(folder / "flagged", simulate_mission(n_dives=3, seed=3), qc={"GPSE_qc": "4"})
    jump = simulate_mission(n_dives=4, seed=7)
    jump.dives[2].gps_meas_en_m[2] += (60e3, 0.0)        # a fix 60 km off: the estimator refuses that dive
    write_seaglider_mission(folder / "jump", jump)
    (folder / "rov").mkdir()
    rov = recorded_run(sim_config(cycles=3), AgentConfig(log_dir=None, learn_every=0, detector=THINNED),
                       folder / "rov" / "run.mcap")
    inputs = [folder, DATA / "sg005-demo", DATA / "usf-bass-2016"]
    attrs = [a for k, v in PUBLISHER.items() for a in ("--attr", f"{k}={v}")]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        nc = run_cli("reprocess", *inputs, "--out", root / "a.nc", "--scheduler", cluster.scheduler_address, *attrs,
                     timeout=600)
    # the Zarr store from the simulated missions alone: the same writer, half the replays
    zarr = run_cli("reprocess", folder, "--out", root / "a.zarr", "--workers", 2, timeout=600)
    return {"root": root, "nc": nc, "zarr": zarr, "sims": sims, "rov": rov, "folder": folder}


def _mission(ds, name):
    return ds.isel(surfacing=np.flatnonzero(ds.mission.values == name))


def _unix(times) -> np.ndarray:
    return np.asarray(times, dtype="datetime64[ns]").astype(np.int64) / 1e9


def test_each_mission_reported_as_it_finishes_and_the_failure_does_not_stop_the_others(archive):
    for run, real in ((archive["nc"], ("sg005-demo", "usf-bass-2016")), (archive["zarr"], ())):
        assert run.returncode == 1, run.stderr
        lines = run.stdout.splitlines()
        done = [line for line in lines if line.startswith("[")]
        assert len(done) == 5 + len(real), run.stdout
        failed = [line for line in done if "FAILED" in line]
        assert len(failed) == 1 and "flagged:" in failed[0] and "GPSE_qc bad" in failed[0]
        for name in ("sim-a", "sim-b", "rov") + real:
            assert sum(bool(re.search(rf"\] {name}: \d+ cycles in [\d.]+ s", line)) for line in done) == 1, name
        assert sum("] jump: 3 cycles (1 refused) in " in line for line in done) == 1
        assert f"1 of {5 + len(real)} missions failed: flagged" in run.stdout
    ds = xr.open_dataset(archive["root"] / "a.nc")
    assert set(ds.mission.values) == {"sim-a", "sim-b", "jump", "rov", "sg005-demo", "usf-bass-2016"}
    assert ds.attrs["failed_missions"].startswith("flagged: ")


def test_zarr_and_netcdf_read_back_the_same(archive):
    b = xr.open_zarr(archive["root"] / "a.zarr").load()
    a = xr.open_dataset(archive["root"] / "a.nc")
    a = a.isel(surfacing=np.isin(a.mission.values, np.unique(b.mission.values)))
    assert set(b.mission.values) == {"sim-a", "sim-b", "jump", "rov"}
    assert a.sizes == b.sizes and set(a.variables) == set(b.variables)
    for name in a.variables:
        assert a[name].attrs.keys() == b[name].attrs.keys(), name
        for key, value in a[name].attrs.items():
            np.testing.assert_array_equal(np.asarray(value), np.asarray(b[name].attrs[key]), err_msg=f"{name} {key}")
        if a[name].dtype.kind in "fM":
            np.testing.assert_array_equal(a[name].values, b[name].values, err_msg=name)
        else:
            assert list(a[name].values) == list(b[name].values), name
    assert b.time.dtype.kind == "M" and a.time.encoding["units"] == "seconds since 1970-01-01T00:00:00+00:00"


@pytest.mark.parametrize("name", ["sg005-demo", "usf-bass-2016", "sim-a", "rov"])
def test_rows_are_the_missions_own_replay(archive, name):
    ds = xr.open_dataset(archive["root"] / "a.nc")
    log, cache = REAL.get(name, (archive["folder"] / name, None))
    rep = replay(log, cache_dir=cache, progress=False)
    cycles = rep.cycles
    skill = rep.core.forecast_skill()
    m = _mission(ds, name)
    assert m.sizes["surfacing"] == len(cycles) > 0 and (m.qc_flag.values != QC_FAIL).all()
    unix = np.array([c["surface_time_s"] for c in cycles]) + rep.unix_offset_s
    np.testing.assert_allclose(_unix(m.time), unix, atol=1e-6)
    np.testing.assert_allclose(m.lat, [c["gps_lat"] for c in cycles])
    np.testing.assert_allclose(m.lon, [c["gps_lon"] for c in cycles])
    T = np.array([c["duration_s"] for c in cycles])
    np.testing.assert_allclose(m.drift_current_east * T, [c["drift_east_m"] for c in cycles])
    np.testing.assert_allclose(m.drift_current_north * T, [c["drift_north_m"] for c in cycles])
    np.testing.assert_allclose((m.forecast_current_east * T)[1:], [c["predicted_drift_east_m"] for c in cycles[1:]])
    assert np.isnan(m.forecast_current_east[0]) and m.qc_flag[0] == QC_NOT_EVALUATED
    per_axis = np.sqrt(0.5 * ((m.forecast_current_east_std * T) ** 2 + (m.forecast_current_north_std * T) ** 2))
    np.testing.assert_allclose(per_axis[1:], [c["predicted_drift_std_m"] for c in cycles[1:]])
    np.testing.assert_allclose(m.forecast_error[1:], skill.driftnav_error_m)
    np.testing.assert_allclose(m.persistence_error[1:], skill.persistence_error_m)
    prev = np.array([(c["drift_east_m"], c["drift_north_m"]) for c in cycles[:-1]]) / T[:-1, None]
    np.testing.assert_allclose(m.persistence_current_east[1:], prev[:, 0])
    for member in cycles[-1]["weights"]:
        w = m[f"weight_{member.replace('-', '_')}"].values
        np.testing.assert_allclose(w, [c["weights"][member] for c in cycles])
    total = sum(m[v].values for v in m.data_vars if v.startswith("weight_"))
    np.testing.assert_allclose(total, 1.0)
    assert list(m.dive.values[1:]) == [str(d) for d in skill.dives]


def test_glider_rows_match_the_simulators_truth(archive):
    ds = xr.open_dataset(archive["root"] / "a.nc")
    for name, sim in archive["sims"].items():
        m = _mission(ds, name)
        dives = sim.dives
        assert list(m.dive.values) == [str(d.number) for d in dives]
        np.testing.assert_allclose(_unix(m.time),
                                   [d.gps_time_s[2] for d in dives], atol=1e-6)
        np.testing.assert_allclose(_unix(m.dive_start_time),
                                   [d.gps_time_s[1] for d in dives], atol=1e-6)
        lat, lon = zip(*(np.ravel(sim.frame.to_latlon(d.gps_meas_en_m[2])) for d in dives))
        np.testing.assert_allclose(m.lat, lat, atol=1e-9)
        np.testing.assert_allclose(m.lon, lon, atol=1e-9)
        true = np.array([d.drift_truth_en_m / d.duration_s for d in dives])
        noise = 5 * 5.0 * np.sqrt(2) / dives[0].duration_s          # 5 sigma of two fixes of 5 m std
        for axis, comp in enumerate(("east", "north")):
            np.testing.assert_allclose(m[f"drift_current_{comp}"], true[:, axis], atol=noise)
            np.testing.assert_allclose(m[f"vehicle_current_{comp}"], true[:, axis], atol=noise)
            # driftnav's current at the last fix, against the simulator's current there
            truth = default_current_en_mps(dives[-1].gps_true_en_m[2], dives[-1].gps_time_s[2])[0][axis]
            assert abs(float(m[f"current_{comp}"][-1]) - truth) < 0.01
        assert (m.vehicle.values == "SG543").all() and (m.log_format.values == "seaglider").all()


def test_the_rov_recording_matches_the_simulators_truth(archive):
    ds = xr.open_dataset(archive["root"] / "a.nc")
    m = _mission(ds, "rov")
    truth = archive["rov"].ap.truth_document()
    cycles = truth["cycles"]
    assert m.sizes["surfacing"] == len(cycles) == 3
    fix_unix = np.array([truth["epoch_unix_s"] + c["first_fix_time_s"] for c in cycles])
    np.testing.assert_allclose(_unix(m.time), fix_unix, atol=30.0)
    lat, lon = zip(*(c["fix_true_latlon_deg"] for c in cycles))
    np.testing.assert_allclose(m.lat, lat, atol=2e-4)
    np.testing.assert_allclose(m.lon, lon, atol=2e-4)
    T = (m.time - m.dive_start_time).values / np.timedelta64(1, "s")
    drift = np.column_stack([m.drift_current_east * T, m.drift_current_north * T])
    assert np.all(np.hypot(*(drift - [c["true_drift_en_m"] for c in cycles]).T) < 20.0)
    assert m.vehicle.values[0].startswith("system 1 uid ") and (m.log_format.values == "mavlink").all()
    assert np.isnan(m.vehicle_current_east).all()


def test_a_refused_dive_is_kept_flagged_fail_without_estimates(archive):
    m = _mission(xr.open_dataset(archive["root"] / "a.nc"), "jump")
    assert m.qc_flag.values.tolist()[2] == QC_FAIL and (np.delete(m.qc_flag.values, 2) != QC_FAIL).all()
    refused = m.isel(surfacing=2)
    for name in ("current_east", "forecast_current_east", "forecast_error", "persistence_error", "weight_static"):
        assert np.isnan(refused[name]), name
    T = float((refused.time - refused.dive_start_time) / np.timedelta64(1, "s"))
    assert float(refused.drift_current_east) * T > 55e3          # the drift it was refused for
    # the next dive is forecast, and scored against persistence, from the dives the estimator kept
    after = m.isel(surfacing=3)
    prev = m.isel(surfacing=1)
    assert float(after.persistence_current_east) == pytest.approx(float(prev.drift_current_east))


def _failures(path) -> dict[str, list]:
    """{checker: [(priority, name, messages)]} of every check that did not fully pass, and no
    checker raised."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # the checker's deprecations; the packaged standard name table
        CheckSuite.load_all_available_checkers()
        suite = CheckSuite()
        ds = suite.load_dataset(str(path))
        out = suite.run_all(ds, ["cf:1.8", "acdd:1.3"], skip_checks=[])
    found = {}
    for checker, (results, errors) in out.items():
        assert not errors, (checker, errors)
        found[checker] = [(r.weight, r.name, r.msgs) for r in results
                          if not (r.value if isinstance(r.value, bool) else r.value[0] == r.value[1])]
    return found


def test_cf_passes_and_acdd_reports_only_what_no_standard_covers(archive):
    found = _failures(archive["root"] / "a.nc")
    assert found["cf:1.8"] == []
    acdd = [f for f in found["acdd:1.3"] if f[0] >= 2]          # highly recommended and recommended
    names = {n.split('"')[1] for w, n, msgs in acdd if n.startswith("variable ")}
    assert names == NO_CF_NAME and all(msgs == ["standard_name"] for w, n, msgs in acdd if n.startswith("variable "))
    globals_ = [msgs for w, n, msgs in acdd if not n.startswith("variable ")]
    # the archive has no vertical coordinate: its currents are depth averages over each dive
    assert globals_ == [["geospatial_vertical_min not present", "geospatial_vertical_max not present",
                         "geospatial_vertical_positive not present", "geospatial_bounds_vertical_crs not present"]]


def test_without_publisher_attributes_acdd_names_them(archive):
    ds = xr.open_dataset(archive["root"] / "a.nc")
    bare = ds.copy()
    bare.attrs = {k: v for k, v in ds.attrs.items() if k not in PUBLISHER}
    bare.to_netcdf(archive["root"] / "bare.nc")
    missing = [m for w, n, msgs in _failures(archive["root"] / "bare.nc")["acdd:1.3"] if w == 2 for m in msgs]
    for key in PUBLISHER:
        assert any(m.startswith(key) or m.startswith(f"acknowledgment/{key}") for m in missing), key


def test_qc_flags_follow_the_forecast_region():
    """Pass within 2.45 sigma (per axis) of the forecast, suspect beyond, not evaluated without a
    forecast, fail where the estimator refused the dive."""
    T = 1000.0
    se = np.full(5, 0.01)                           # per-axis std 10 m over 1000 s
    cols = {"time": np.full(5, T), "dive_start_time": np.zeros(5), "forecast_current_east_std": se,
            "forecast_current_north_std": se, "forecast_error": np.array([24.4, 24.6, np.nan, 1.0, 1.0])}
    flags = qc_flags([True, True, True, False, True], cols)
    assert flags.tolist() == [QC_PASS, QC_SUSPECT, QC_NOT_EVALUATED, QC_FAIL, QC_PASS]


def test_the_method_names_the_estimator():
    assert "ensemble of candidate priors (persistence, static" in method_text(make_estimator())
    assert "one prior (kernel incompressible, time model se)" in method_text(CurrentEstimator(time_model="se"))


def test_missions_are_found_in_folders_and_named_apart(tmp_path):
    mission = simulate_mission(n_dives=2, seed=1)
    for parent in ("a", "b"):
        for name in ("sg", "sg2"):
            write_seaglider_mission(tmp_path / parent / name, mission)
    slocum = tmp_path / "c" / "unit-1"
    (slocum / "cac").mkdir(parents=True)
    (slocum / "binary").mkdir()
    for f in sorted((DATA / "usf-bass-2016" / "binary").iterdir())[:2]:
        (slocum / "binary" / f.name).write_bytes(f.read_bytes())
    (tmp_path / "c" / "README.md").write_text("notes\n")
    found, skipped = find_missions([tmp_path / "a", tmp_path / "b", tmp_path / "c", tmp_path / "a" / "sg"])
    assert [m.name for m in found] == ["a/sg", "a/sg2", "b/sg", "b/sg2", "unit-1"]
    assert found[4].log == slocum / "binary" and found[4].cache_dir == slocum / "cac"
    assert skipped == [tmp_path / "c" / "README.md"]
    with pytest.raises(ValueError, match="not a mission"):
        find_missions([slocum / "cac"])


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    run = run_cli("reprocess", DATA / "sg005-demo", "--out", tmp_path / "out.csv")
    assert run.returncode == 2 and "expected a name ending .zarr" in run.stderr
    run = run_cli("reprocess", tmp_path, "--out", tmp_path / "out.nc")
    assert run.returncode == 2 and "not a mission" in run.stderr
    (tmp_path / "notes.zarr").mkdir()
    (tmp_path / "notes.zarr" / "keep.txt").write_text("mine\n")
    run = run_cli("reprocess", DATA / "sg005-demo", "--out", tmp_path / "notes.zarr")
    assert run.returncode == 2 and "is not a Zarr store" in run.stderr
    assert (tmp_path / "notes.zarr" / "keep.txt").read_text() == "mine\n"
