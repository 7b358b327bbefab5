"""Glider logs through `agent replay`: the same cycles, channels, summary and field export as a
MAVLink log, checked against the simulated mission's truth and a hand-computed persistence."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from agent.core.config import AgentConfig
from agent.core.estimator_config import EstimatorConfig, PriorConfig
from agent.shell.replay import recorded_estimate, replay
from sim.gliderlogs import simulate_mission, write_ioos_profiles, write_seaglider_dive, write_seaglider_mission
from tests.support.cli import error_lines, run_cli

ROOT = Path(__file__).parents[1]


def test_a_seaglider_folder_replays_into_cycles_mcap_summary_and_field(tmp_path):
    mission = simulate_mission(n_dives=6, seed=4)
    folder = tmp_path / "sg"
    write_seaglider_mission(folder, mission)
    out, summary = tmp_path / "out.mcap", tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-m", "agent", "replay", folder, "--out", out, "--summary-json", summary],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "next-dive drift forecast RMS: driftnav" in proc.stdout and "(5 dives)" in proc.stdout
    s = json.loads(summary.read_text())
    assert len(s["cycles"]) == 6
    for c, dive in zip(s["cycles"], mission.dives):       # drifts to the fix noise (2 fixes, 5 m each)
        err = math.hypot(c["drift_east_m"] - dive.drift_truth_en_m[0], c["drift_north_m"] - dive.drift_truth_en_m[1])
        assert err < 5 * 5.0 * math.sqrt(2), err
    # persistence by hand: the previous dive's drift rate times this dive's duration
    cyc = s["cycles"]
    pers = [math.hypot(cyc[k]["drift_east_m"] - cyc[k - 1]["drift_east_m"] / cyc[k - 1]["duration_s"] * cyc[k]["duration_s"],
                       cyc[k]["drift_north_m"] - cyc[k - 1]["drift_north_m"] / cyc[k - 1]["duration_s"] * cyc[k]["duration_s"])
            for k in range(1, len(cyc))]
    assert math.isclose(s["forecast"]["rms_m"]["persistence"], float(np.sqrt(np.mean(np.square(pers)))), rel_tol=1e-9)
    assert s["forecast"]["rms_m"]["onboard"] is not None         # the basestation's own currents
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/driftnav/cycle", "/current/field", "/cycle/tracks", "/driftnav/estimate"} <= topics
    # the estimate rebuilt from the output's recorded cycles is the replay's own
    rebuilt, direct = recorded_estimate(out), replay(folder, progress=False)
    pts = np.array([[0.0, 0.0], [3e3, -2e3]])
    np.testing.assert_array_equal(rebuilt.estimator.predict(pts)[0], direct.estimator.predict(pts)[0])
    field = subprocess.run([sys.executable, "-m", "agent", "field", out, "--grid", "47.55,47.65,-125.3,-125.1,3,3"],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert field.returncode == 0, field.stderr[-2000:]
    assert len(json.loads(field.stdout)["points"]) == 9
    pytest.importorskip("matplotlib", reason="the Fig. 3 plot needs the plot extra")
    png = tmp_path / "sg.png"
    plot = subprocess.run([sys.executable, "-m", "agent", "plot", out, "--png", png], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert plot.returncode == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", plot.stderr[-2000:]


M2_PERIOD_S = 12.42 * 3600.0


def _tidal_current(en_m, time_s):
    """A steady current with a gentle shear plus a uniform M2 tidal ellipse (0.15 x 0.06 m/s)."""
    en = np.atleast_2d(en_m)
    phase = 2.0 * math.pi * time_s / M2_PERIOD_S
    return np.column_stack([0.08 + 2e-6 * en[:, 1] + 0.15 * math.cos(phase),
                            np.full(len(en), -0.04 + 0.06 * math.sin(phase))])


def test_a_glider_replay_forecasts_a_tidal_mission_better_than_persistence(tmp_path):
    """Without a configured prior a glider log gets the ensemble of candidate priors: on 4 h dives
    in a tide its next-dive forecast beats persistence by more than 30 %, the tidal member carries
    the weight, and a configured single static prior is honoured (and forecasts worse)."""
    mission = simulate_mission(n_dives=12, seed=0, dive_s=4 * 3600.0, current=_tidal_current)
    folder = tmp_path / "sg"
    write_seaglider_mission(folder, mission)
    combined = replay(folder, progress=False)
    static = replay(folder, progress=False, config=AgentConfig(estimator=EstimatorConfig(prior=PriorConfig())))
    weights = combined.estimator.weights_
    assert max(weights, key=weights.get) == "tidal", weights
    assert static.estimator.config.prior.time_model == "static" and not static.estimator.config.prior.constituents
    skill, static_skill = combined.core.forecast_skill(), static.core.forecast_skill()
    assert skill.n_dives == 11
    assert skill.driftnav_rms_m < 0.7 * skill.persistence_rms_m, (skill.line(), static_skill.line())
    assert skill.driftnav_rms_m < static_skill.driftnav_rms_m


DATA = ROOT / "tests" / "data"


@pytest.mark.slow
def test_the_real_missions_in_tests_data_replay_as_a_user_types_it(tmp_path):
    """`python -m agent replay tests/data/...` on the two real missions: every dive a cycle, the
    forecast report names the gliders' own dives."""
    sg = run_cli("replay", DATA / "sg005-demo", "--summary-json", tmp_path / "sg.json", timeout=300)
    assert sg.returncode == 0, sg.stderr[-2000:]
    assert "5 cycles replayed" in sg.stdout and "(4 dives)" in sg.stdout
    s = json.loads((tmp_path / "sg.json").read_text())
    assert s["partial"] is False and [d["dive"] for d in s["forecast"]["dives"]] == [2, 3, 4, 5]
    usf = DATA / "usf-bass-2016"
    sl = run_cli("replay", usf / "binary", "--cache-dir", usf / "cac", "--summary-json", tmp_path / "sl.json",
                 timeout=300)
    assert sl.returncode == 0, sl.stderr[-2000:]
    s = json.loads((tmp_path / "sl.json").read_text())
    assert len(s["cycles"]) == 17 and s["forecast"]["dives"][0]["dive"] == "2016-252-1-4"
    assert "usf-bass:" in sl.stderr                         # the mission's assumptions, under its vehicle
    folder = run_cli("replay", usf)                         # the mission folder: says where its log is
    assert folder.returncode == 2 and "binary holds slocum files" in error_lines(folder)[-1]


def test_a_glider_log_without_a_dive_fails_and_writes_no_summary(tmp_path):
    mission = simulate_mission(n_dives=2, seed=4)
    for d in mission.dives:
        write_seaglider_dive(tmp_path / f"p543{d.number:04d}.nc", mission, d, qc={"GPS2_qc": "4"})
    summary = tmp_path / "s.json"
    proc = run_cli("replay", tmp_path, "--summary-json", summary)
    lines = error_lines(proc)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert "no dive found in 2 Seaglider files" in lines[-1] and "GPS2_qc bad" in lines[-1]
    assert not summary.exists()


HIDE_H5PY = "import sys; sys.modules['h5py'] = None; from agent.__main__ import main; raise SystemExit(main(sys.argv[1:]))"


def test_without_h5py_a_netcdf4_seaglider_folder_says_what_it_is_and_what_to_install(tmp_path):
    pytest.importorskip("h5netcdf", reason="the NetCDF 4 test files are written with h5netcdf")
    write_seaglider_mission(tmp_path, simulate_mission(n_dives=3, seed=4), netcdf4=True)
    proc = run_cli("replay", tmp_path, python_code=HIDE_H5PY)
    lines = error_lines(proc)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr[-2000:]
    assert "3 NetCDF 4 (HDF5) files (Seaglider basestation dive files)" in lines[0]
    assert "pip install 'driftnav[netcdf4]'" in lines[0] and "IOOS" not in lines[0]


def test_format_overrides_what_the_content_suggests(tmp_path):
    """A folder of IOOS profiles (NetCDF 3) with one Seaglider dive file among them is no one
    format; `--format ioos` reads its IOOS profiles; `--format seaglider` on a profile names
    what is missing."""
    mission = simulate_mission(n_dives=4, seed=4)
    write_ioos_profiles(tmp_path, mission, netcdf3=True)
    write_seaglider_dive(tmp_path / "p5430001.nc", mission, mission.dives[0])
    assert run_cli("replay", tmp_path).returncode == 2
    proc = run_cli("replay", tmp_path, "--format", "ioos")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "4 depth-averaged currents from 8 profile files" in proc.stderr
    profile = next(tmp_path.glob("sg543-*.nc"))
    wrong = run_cli("replay", profile, "--format", "seaglider")
    assert wrong.returncode == 2 and "log_gps_time" in error_lines(wrong)[-1]
